"""The condensed MPC (eq. 5-9): construction, solvers, and the LQR oracle."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from autopilot.mpc import CondensedMpc, MpcConfig
from evtol.lpv import build_family


@pytest.fixture(scope="module")
def model(airframe):
    fam = build_family(airframe, 1)
    return fam.evaluate(2.5)


def _naive_qp(A, B, q, r, N, dx, ref):
    """Eq. (8)-(9) literally: stacked A_hat, B_hat, Q_hat, R_hat (m = 1..N; m = 0 is constant)."""
    n, m = B.shape
    A_hat = np.vstack([np.linalg.matrix_power(A, i) for i in range(1, N + 1)])
    B_hat = np.zeros((N * n, N * m))
    for i in range(1, N + 1):
        for j in range(i):
            B_hat[(i - 1) * n : i * n, j * m : (j + 1) * m] = np.linalg.matrix_power(A, i - 1 - j) @ B
    Q_hat = np.kron(np.eye(N), np.diag(q))
    R_hat = np.kron(np.eye(N), np.diag(r))
    H = R_hat + B_hat.T @ Q_hat @ B_hat
    c = B_hat.T @ Q_hat @ (A_hat @ dx - np.tile(ref, N))
    return H, c


def test_condensed_hessian_and_gradient_match_the_literal_eq_8_construction(model):
    cfg = MpcConfig(horizon=8)
    mpc = CondensedMpc(cfg)
    mpc.set_model(model.A, model.B)
    rng = np.random.default_rng(3)
    dx = rng.normal(size=18) * 0.1
    ref = np.zeros(18)
    ref[2:6] = rng.normal(size=4) * 0.01
    H, c = _naive_qp(model.A, model.B, np.array(cfg.q_diag), np.array(cfg.r_diag), cfg.horizon, dx, ref)
    np.testing.assert_allclose(mpc.hessian, H, rtol=1e-10, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(mpc.gradient(dx, ref), c, rtol=1e-9, atol=1e-12 * np.abs(c).max())


def test_active_set_fast_path_returns_the_piqp_optimum_with_active_bounds(model, airframe):
    rng = np.random.default_rng(7)
    fast = CondensedMpc(MpcConfig(solver="active_set"))
    ref_solver = CondensedMpc(MpcConfig(solver="piqp", eps_abs=1e-10, eps_rel=1e-10, max_iter=200))
    for m in (fast, ref_solver):
        m.set_model(model.A, model.B)
    u_max = np.full(6, airframe.torque_cap_input_rad_s2)
    n_active = 0
    for _ in range(10):
        dx = np.zeros(18)
        dx[3:6] = rng.normal(size=3) * 0.05  # rate errors large enough to saturate inputs
        dx[2] = rng.normal() * 0.1
        ref = np.zeros(18)
        lb, ub = -model.u0, u_max - model.u0
        a = fast.solve(dx, ref, lb, ub)
        b = ref_solver.solve(dx, ref, lb, ub)
        assert a.ok and b.ok
        Ua, Ub = a.du.ravel(), b.du.ravel()
        xl, xu = np.tile(lb, 20), np.tile(ub, 20)
        n_active += int(np.sum((Ua <= xl + 1e-9) | (Ua >= xu - 1e-9)))
        H, c = fast.hessian, fast.gradient(dx, ref)
        f_a, f_b = 0.5 * Ua @ H @ Ua + c @ Ua, 0.5 * Ub @ H @ Ub + c @ Ub
        # The fast path is the exact optimum: never worse than PIQP's interior-point answer, and its
        # projected gradient vanishes (KKT). PIQP agrees to its own tolerance.
        assert f_a <= f_b + 1e-12 * abs(f_b)
        g = H @ Ua + c
        proj = np.where(Ua <= xl + 1e-9, np.minimum(g, 0), np.where(Ua >= xu - 1e-9, np.maximum(g, 0), g))
        assert np.max(np.abs(proj)) < 1e-8 * (1 + np.abs(c).max())
        np.testing.assert_allclose(Ua, Ub, atol=1e-4 * (1 + np.abs(Ub).max()))
    assert fast.stats.active_set_solves > 0
    assert n_active > 0, "the problems must exercise active bounds"


def test_failed_piqp_solve_is_reported_not_returned_as_a_plan(model):
    mpc = CondensedMpc(MpcConfig(solver="piqp", max_iter=1))
    mpc.set_model(model.A, model.B)
    dx = np.zeros(18)
    dx[3] = 0.05
    sol = mpc.solve(dx, np.zeros(18), -model.u0, 200.0 - model.u0)
    assert not sol.ok
    assert np.all(sol.du == 0.0)
    assert mpc.stats.failures == 1
    assert "MAX_ITER" in sol.status


def test_non_finite_problem_data_is_refused(model):
    mpc = CondensedMpc(MpcConfig())
    mpc.set_model(model.A, model.B)
    dx = np.zeros(18)
    dx[0] = np.nan
    sol = mpc.solve(dx, np.zeros(18), -model.u0, 200.0 - model.u0)
    assert not sol.ok and np.all(np.isfinite(sol.du))


@pytest.mark.parametrize(
    "bad",
    [dict(horizon=0), dict(control_horizon=21), dict(r_diag=(0.0,) * 6), dict(q_diag=(0.0,) * 18),
     dict(q_diag=(np.nan,) + (1.0,) * 17), dict(solver="osqp")],
)
def test_mpc_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        MpcConfig(**bad)


def test_unconstrained_long_horizon_mpc_cost_approaches_the_lqr_cost(airframe):
    """Oracle: with constraints inactive and a long horizon, receding-horizon MPC ~ infinite-horizon LQR.

    A coarser step (0.1 s) lets a 10 s horizon stay small; Q weights every state so that the LQR
    problem is well posed (detectable).
    """
    dt = 0.1
    fam = build_family(airframe, 1, dt_s=dt)
    A, B = fam.A[0], fam.B[0]
    q = np.ones(18)
    r = np.full(6, 1e-2)
    P = solve_discrete_are(A, B, np.diag(q), np.diag(r))
    x0 = np.zeros(18)
    x0[0], x0[3], x0[6], x0[11], x0[12] = 0.05, 0.01, 0.005, 0.05, 0.5
    lqr_cost = float(x0 @ P @ x0)

    mpc = CondensedMpc(MpcConfig(q_diag=tuple(q), r_diag=tuple(r), horizon=100, control_horizon=1, dt_s=dt))
    mpc.set_model(A, B)
    big = np.full(6, 1e9)
    x = x0.copy()
    cost = 0.0
    for _ in range(400):
        sol = mpc.solve(x, np.zeros(18), -big, big)
        assert sol.ok
        u = sol.du[0]
        cost += float(x @ (q * x) + u @ (r * u))
        x = A @ x + B @ u
    ratio = cost / lqr_cost
    assert 0.99 < ratio < 1.01, ratio
