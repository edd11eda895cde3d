"""The condensed MPC (eq. 5-9): construction, solvers, the compiled path against the reference, and the LQR oracle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

import autopilot.mpc as mpc_module
from autopilot.mpc import CondensedMpc, MpcConfig, MpcSolution
from autopilot.mpc_kernels import COMPILED, REFERENCE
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


_BOTH = pytest.mark.parametrize("kernels", [COMPILED, REFERENCE], ids=["compiled", "reference"])


@pytest.mark.parametrize("kernels", [COMPILED, REFERENCE], ids=["structured_kernel", "dense_reference"])
def test_condensed_hessian_and_gradient_match_the_literal_eq_8_construction(model, kernels):
    cfg = MpcConfig(horizon=8)
    mpc = CondensedMpc(cfg, kernels)
    mpc.set_model(model.A, model.B)
    rng = np.random.default_rng(3)
    dx = rng.normal(size=18) * 0.1
    ref = np.zeros(18)
    ref[2:6] = rng.normal(size=4) * 0.01
    H, c = _naive_qp(model.A, model.B, np.array(cfg.q_diag), np.array(cfg.r_diag), cfg.horizon, dx, ref)
    np.testing.assert_allclose(mpc.hessian, H, rtol=1e-10, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(mpc.gradient(dx, ref), c, rtol=1e-9, atol=1e-12 * np.abs(c).max())
    assert np.array_equal(mpc.hessian, mpc.hessian.T), "H must be exactly symmetric (Cholesky, PIQP)"


@pytest.mark.parametrize("q_diag", [MpcConfig().q_diag, (0.0,) * 4 + (5.0,) + (0.0,) * 11 + (2.0, 0.0)],
                         ids=["table4", "two_weighted_states"])
def test_structured_condensing_kernel_matches_the_dense_reference_to_rounding(model, q_diag):
    cfg = MpcConfig(q_diag=q_diag, horizon=13, control_horizon=3)
    fast, ref = CondensedMpc(cfg), CondensedMpc(cfg, kernels=REFERENCE)
    fast.set_model(model.A, model.B)
    ref.set_model(model.A, model.B)
    np.testing.assert_allclose(fast.hessian, ref.hessian, rtol=0, atol=1e-14 * np.abs(ref.hessian).max())
    rng = np.random.default_rng(11)
    dx, dx_ref = rng.normal(size=18), rng.normal(size=18)
    c_ref = ref.gradient(dx, dx_ref)
    np.testing.assert_allclose(fast.gradient(dx, dx_ref), c_ref, rtol=0, atol=1e-14 * np.abs(c_ref).max())


def test_condense_kernel_and_reference_write_the_same_arrays_from_the_same_arguments(model):
    """The pair's shared signature: every output array (H, F', Gsum') written in full, equal to rounding."""
    N, q = 9, np.asarray(MpcConfig().q_diag)
    rows = np.flatnonzero(q > 0).astype(np.int64)
    r_hat = np.tile(np.asarray(MpcConfig().r_diag), N)
    A, B = np.ascontiguousarray(model.A), np.ascontiguousarray(model.B)
    n, nv = A.shape[0], N * B.shape[1]
    out = {}
    for kernels in (COMPILED, REFERENCE):
        H, Ft, Gsum_t = np.full((nv, nv), np.nan), np.full((n, nv), np.nan), np.full((rows.size, nv), np.nan)
        kernels.condense(A, B, rows, q[rows], r_hat, N, H, Ft, Gsum_t)
        out[kernels.name] = (H, Ft, Gsum_t)
    for a, b in zip(out["compiled"], out["reference"], strict=True):
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14 * np.abs(b).max())


def _seeded_qps(model, u_cap, n, seed):
    """(dx, dx_ref, du_lb, du_ub) of eq. (9) around the model's trim: rate and speed errors large enough
    to saturate inputs, limits anywhere from 30% to 100% of the torque cap (many active bounds)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        dx = np.zeros(18)
        dx[0:2] = rng.normal(size=2) * 0.1
        dx[2] = rng.normal() * 0.1
        dx[3:6] = rng.normal(size=3) * 0.05
        dx[6:9] = rng.normal(size=3) * 0.01
        dx_ref = np.zeros(18)
        dx_ref[2:6] = rng.normal(size=4) * 0.01
        u_max = u_cap * rng.uniform(0.3, 1.0, 6)
        yield dx, dx_ref, -model.u0, u_max - model.u0


def _assert_same_solution(a: MpcSolution, b: MpcSolution) -> None:
    assert (a.ok, a.status, a.iterations) == (b.ok, b.status, b.iterations)
    assert a.du.shape == b.du.shape
    np.testing.assert_allclose(a.du, b.du, rtol=0, atol=1e-11 * (1.0 + np.abs(b.du).max()))


@pytest.mark.parametrize("cfg", [MpcConfig(), MpcConfig(active_set_max_iter=1), MpcConfig(solver="piqp")],
                         ids=["active_set", "active_set_1_iteration_then_piqp", "piqp_only"])
def test_compiled_solve_matches_the_reference_solve_on_seeded_qps(airframe, cfg):
    """The kernel path (gradient, bounds, checks, active set with pooled factors) against the numpy/scipy
    reference, QP after QP with the warm start carried over: same status, same counters, same warm start,
    the same optimum to rounding; PIQP gets the same data when the active set does not settle."""
    from evtol.lpv import build_family

    fam = build_family(airframe, 1)
    fast, ref = CondensedMpc(cfg), CondensedMpc(cfg, kernels=REFERENCE)
    for rho in (1.0, 2.6, 3.0, 4.0):  # each set_model must drop the factors of the previous H
        m = fam.evaluate(rho)
        fast.set_model(m.A, m.B)
        ref.set_model(m.A, m.B)
        assert fast.factor_pool.cached == ref.factor_pool.cached == 0
        for dx, dx_ref, lb, ub in _seeded_qps(m, airframe.torque_cap_input_rad_s2, 40, seed=int(10 * rho)):
            _assert_same_solution(fast.solve(dx, dx_ref, lb, ub), ref.solve(dx, dx_ref, lb, ub))
            for a, b in zip(fast.warm_start, ref.warm_start, strict=True):
                assert np.array_equal(a, b)
            assert fast.factor_pool == ref.factor_pool
    assert dataclasses.asdict(fast.stats) == dataclasses.asdict(ref.stats)
    if cfg.solver == "active_set" and cfg.active_set_max_iter > 1:
        assert fast.stats.active_set_solves > 0
    if cfg.active_set_max_iter == 1 or cfg.solver == "piqp":
        assert fast.stats.piqp_solves > 0


def test_compiled_active_set_with_a_two_slot_factor_pool_evicts_and_stays_exact(airframe, monkeypatch):
    """A pool smaller than the number of free sets in play: factors are evicted (FIFO) and recomputed,
    and the answers stay those of the reference (same pool size, same FIFO bookkeeping, its own factors
    from scipy's dpotrf) and of a reference with the default 32 slots."""
    from evtol.lpv import build_family

    roomy = CondensedMpc(MpcConfig(), kernels=REFERENCE)
    monkeypatch.setattr(mpc_module, "CHOL_CACHE_SIZE", 2)
    fast, ref = CondensedMpc(MpcConfig()), CondensedMpc(MpcConfig(), kernels=REFERENCE)
    assert fast.factor_pool.slots == ref.factor_pool.slots == 2 and roomy.factor_pool.slots == 32
    m = build_family(airframe, 4).evaluate(1.7)
    for mpc in (fast, ref, roomy):
        mpc.set_model(m.A, m.B)
    for dx, dx_ref, lb, ub in _seeded_qps(m, airframe.torque_cap_input_rad_s2, 60, seed=5):
        a = fast.solve(dx, dx_ref, lb, ub)
        _assert_same_solution(a, ref.solve(dx, dx_ref, lb, ub))
        _assert_same_solution(a, roomy.solve(dx, dx_ref, lb, ub))
        assert fast.factor_pool == ref.factor_pool
    assert fast.factor_pool.factorizations > 2, "more factorizations than slots: eviction exercised"
    assert fast.factor_pool.cached == 2
    assert roomy.factor_pool.factorizations < fast.factor_pool.factorizations


def test_active_set_alone_on_given_qps_kernel_equals_reference_and_piqp(model, airframe):
    """``set_hessian`` + ``active_set`` (the benchmark's entry: H, c, bounds given) in both implementations,
    QP after QP with the warm start and the factor pool carried over, and against ``solve_piqp``."""
    src = CondensedMpc(MpcConfig(solver="piqp"))
    src.set_model(model.A, model.B)
    fast, ref = CondensedMpc(MpcConfig()), CondensedMpc(MpcConfig(), kernels=REFERENCE)
    for mpc in (fast, ref):
        mpc.set_hessian(src.hessian)
    accepted = 0
    for dx, dx_ref, lb, ub in _seeded_qps(model, airframe.torque_cap_input_rad_s2, 30, seed=2):
        c, xl, xu = src.gradient(dx, dx_ref), np.tile(lb, 20), np.tile(ub, 20)
        a, b = fast.active_set(c, xl, xu), ref.active_set(c, xl, xu)
        assert (a is None) == (b is None)
        assert fast.factor_pool == ref.factor_pool
        if a is not None:
            accepted += 1
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-11 * (1.0 + np.abs(b).max()))
            # The exact optimum is never worse than PIQP's interior-point answer (which, at its tolerance,
            # can sit a few 1e-2 away from it when many bounds are active).
            p = src.solve_piqp(c, xl, xu).du.ravel()
            H = src.hessian
            f_a, f_p = 0.5 * a @ H @ a + c @ a, 0.5 * p @ H @ p + c @ p
            assert f_a <= f_p + 1e-12 * abs(f_p)
    assert accepted > 20 and fast.stats.solves == 0, "active_set alone leaves the counters alone"


@_BOTH
def test_non_finite_or_crossed_bounds_are_refused_by_both_implementations(model, kernels):
    mpc = CondensedMpc(MpcConfig(), kernels)
    mpc.set_model(model.A, model.B)
    lb, ub = -model.u0, 200.0 - model.u0
    bad_ub = ub.copy()
    bad_ub[2] = np.inf
    crossed = lb.copy()
    crossed[5] = ub[5] + 1.0
    assert mpc.solve(np.zeros(18), np.zeros(18), lb, bad_ub).status == "non-finite problem data"
    assert mpc.solve(np.zeros(18), np.zeros(18), crossed, ub).status == "infeasible bounds"
    sol = mpc.solve(np.zeros(18), np.full(18, np.nan), lb, ub)
    assert not sol.ok and sol.status == "non-finite problem data" and np.all(sol.du == 0.0)
    assert mpc.stats.failures == 3 and mpc.stats.solves == 3
    assert mpc.stats.active_set_solves == 0 and mpc.stats.piqp_solves == 0
    A = model.A.copy()
    A[3, 4] = np.nan  # a broken model: non-finite H, F
    mpc.set_model(A, model.B)
    dx = np.zeros(18)
    dx[3] = 0.01
    sol = mpc.solve(dx, np.zeros(18), lb, ub)
    assert not sol.ok and sol.status == "non-finite problem data" and np.all(np.isfinite(sol.du))


@_BOTH
def test_solve_takes_strided_and_read_only_vectors_and_refuses_wrong_shapes(model, kernels):
    mpc = CondensedMpc(MpcConfig(), kernels)
    mpc.set_model(model.A, model.B)
    dx = np.zeros(36)[::2]  # strided
    dx[3] = 0.01
    lb = -model.u0.copy()
    lb.setflags(write=False)
    a = mpc.solve(dx, np.zeros(18), lb, 200.0 - model.u0)
    b = mpc.solve(np.ascontiguousarray(dx), np.zeros(18), -model.u0, 200.0 - model.u0)
    _assert_same_solution(a, b)
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(np.zeros(17), np.zeros(18), lb, 200.0 - model.u0)
    with pytest.raises(ValueError, match="shape"):
        mpc.solve(np.zeros(18), np.zeros(18), lb[:5], 200.0 - model.u0)


def test_fast_mpc_solution_constructor_builds_the_same_frozen_dataclass():
    du = np.zeros((2, 6))
    a = mpc_module._mpc_solution(du, True, "ACTIVE_SET_KKT", 0)
    b = MpcSolution(du=du, ok=True, status="ACTIVE_SET_KKT", iterations=0)
    assert type(a) is MpcSolution and repr(a) == repr(b) and vars(a).keys() == vars(b).keys()
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.ok = False  # type: ignore[misc]


@_BOTH
def test_active_set_fast_path_returns_the_piqp_optimum_with_active_bounds(model, airframe, kernels):
    rng = np.random.default_rng(7)
    fast = CondensedMpc(MpcConfig(solver="active_set"), kernels)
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


@_BOTH
def test_failed_piqp_solve_is_reported_not_returned_as_a_plan(model, kernels):
    mpc = CondensedMpc(MpcConfig(solver="piqp", max_iter=1), kernels)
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
