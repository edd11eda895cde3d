"""Hover controller pieces: scheduler (eq. 3, 14), reference compensation (eq. 15), safe fallbacks, and the
compiled control step against its numpy reference (autopilot.controller_kernel), step by step."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from autopilot import controller_kernel as ck
from autopilot import mpc_kernels as mk
from autopilot.config import PresetError, controller_config, load_preset
from autopilot.control import ControlOutput, HoldPoint
from autopilot.controller import ControllerConfig, HoverController, _control_output
from autopilot.mpc import MpcConfig
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from autopilot.scheduler import InputLimits, measured_input_limit, scheduled_rho
from evtol.dynamics import input_limit
from evtol.lpv import build_all_families, rho_from_speed
from evtol.messages import HEALTHY, FailureStatus
from evtol.trim import trim


def _reference_controller(airframe, cfg, families) -> HoverController:
    return HoverController(airframe, cfg, families, kernels=ck.REFERENCE, mpc_kernels=mk.REFERENCE)


def _step(ctl: HoverController, x, status=HEALTHY, t_s: float = 0.0) -> ControlOutput:
    """One controller step with the eq. (14) limits the flight core would give it."""
    x = np.asarray(x, dtype=float) if not isinstance(x, np.ndarray) else x
    return ctl.update(t_s, x, status, InputLimits(ctl.airframe).u_max(status, np.asarray(x, dtype=float)))


@pytest.fixture(scope="module")
def families(airframe):
    return build_all_families(airframe)


def _x_with_speeds(n) -> np.ndarray:
    x = np.zeros(18)
    x[12:18] = n
    return x


def test_scheduler_rho_follows_eq3_and_is_capped_at_the_failure_equilibrium(airframe):
    s = InputLimits(airframe)
    n_h = airframe.hover_speed_rad_s
    status = FailureStatus(1, 0.33)
    n = np.full(6, n_h)
    n[0] = 90.0
    sch = s.schedule(status, _x_with_speeds(n))
    assert sch.rho == pytest.approx(1 + 3 * (1 - (90.0 / n_h) ** 3))
    assert not sch.rho_clamped
    n[0] = 40.0  # slower than the 33% equilibrium (69.6 rad/s): capped at rho(r) = 3.01
    sch = s.schedule(status, _x_with_speeds(n))
    assert sch.rho == pytest.approx(1 + 3 * 0.67) and sch.rho_clamped
    assert s.schedule(FailureStatus(), _x_with_speeds(n)).rho == 1.0
    assert scheduled_rho(math.nan, n_h, 0.33) == (pytest.approx(1 + 3 * 0.67), True)  # no speed: the cap


def test_input_limits_are_eq14_for_the_failed_motor_and_peak_power_for_the_others(airframe):
    s = InputLimits(airframe)
    n = np.full(6, 110.0)
    sch = s.schedule(FailureStatus(4, 0.33), _x_with_speeds(n))
    Ph, Ip = airframe.hover_power_W, airframe.rotor_spin_kg_m2
    assert sch.u_max[3] == pytest.approx(0.33 * Ph / (Ip * 110.0))
    assert sch.u_max[0] == pytest.approx(min(2.0 * Ph / (Ip * 110.0), airframe.torque_cap_input_rad_s2))
    assert s.schedule(FailureStatus(2, 0.0), _x_with_speeds(n)).u_max[1] == 0.0


def test_measured_limits_are_the_plants_eq14_with_unknown_and_negative_speeds_as_zero(airframe):
    """The controller's limits and the plant's ESCs evaluate the same eq. (14) (evtol.dynamics)."""
    lim = InputLimits(airframe)
    rng = np.random.default_rng(5)
    for _ in range(100):
        n = rng.uniform(-5.0, 160.0, 6)
        n[rng.integers(6)] = np.nan
        st = FailureStatus(int(rng.integers(1, 7)), float(rng.uniform(0.0, 1.0)))
        avail = lim.available_power_W(st)
        expected = input_limit(np.maximum(np.where(np.isfinite(n), n, 0.0), 0.0), avail, lim.packed_params)
        assert np.array_equal(measured_input_limit(_x_with_speeds(n), avail, lim.packed_params), expected)
    assert rho_from_speed(math.nan, airframe.hover_speed_rad_s) == (1.0, True)


def test_failure_status_refuses_bad_values():
    with pytest.raises(ValueError):
        FailureStatus(7, 0.5)
    with pytest.raises(ValueError):
        FailureStatus(1, math.nan)
    with pytest.raises(ValueError):
        FailureStatus(1, 1.5)


def test_reference_compensation_is_eq15_with_table4_saturations():
    ref = ReferenceCompensator(ReferenceConfig(), 1e-3)
    dx = np.zeros(18)
    dx[0], dx[1], dx[6], dx[7], dx[8], dx[11] = 0.01, 0.02, 0.003, -0.004, 0.005, 0.1
    r = ref.raw(dx)
    np.testing.assert_allclose(r, [-0.3 * 0.1, 0.1 * 0.02 - 1.5 * -0.004, -0.1 * 0.01 - 1.5 * 0.003, -1.0 * 0.005])
    dx[7] = 2.0  # pitch beyond the 0.5 rad saturation; rate reference saturates at 0.03 rad/s
    dx[1] = 10.0
    r = ref.raw(dx)
    assert r[1] == pytest.approx(-0.03)
    dx[7] = 0.0  # forward speed saturates at 5 m/s before the gain: 0.1 * 5 = 0.5 -> 0.03 rad/s
    assert ref.raw(dx)[1] == pytest.approx(0.03)


def test_reference_filter_is_first_order_with_a_0p2_s_time_constant():
    ref = ReferenceCompensator(ReferenceConfig(), 1e-3)
    dx = np.zeros(18)
    dx[11] = 0.1  # vz reference target -0.03 m/s
    out = None
    for _ in range(200):  # one time constant
        out = ref.step(dx)
    assert out[2] == pytest.approx(-0.03 * (1 - math.exp(-1.0)), rel=1e-6)
    assert np.all(out[[0, 1, 6, 7, 8, 9, 10, 11]] == 0.0)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_controller_holds_healthy_trim_exactly_at_equilibrium(airframe, families, compiled):
    ctl = (HoverController if compiled else _reference_controller)(airframe, ControllerConfig(), families)
    t = trim(airframe, None, 1.0)
    for _ in range(10):
        out = _step(ctl, t.x0)
        np.testing.assert_allclose(out.u, t.u0, atol=1e-6)
    assert ctl.counters.solves == 3  # Nc = 4: solves at steps 0, 4, 8


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_nan_measurement_gives_the_clipped_trim_input_and_is_counted(airframe, families, compiled):
    ctl = (HoverController if compiled else _reference_controller)(airframe, ControllerConfig(), families)
    x = trim(airframe, 1, 0.33).x0.copy()
    x[3] = np.nan
    out = _step(ctl, x, FailureStatus(1, 0.33))
    assert np.all(np.isfinite(out.u)) and out.fallback
    assert np.all(out.u >= 0) and np.all(out.u <= out.u_max)
    assert ctl.counters.bad_measurements == 1


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_failed_qp_falls_back_to_a_finite_command_within_limits(airframe, families, compiled):
    cfg = ControllerConfig(mpc=MpcConfig(solver="piqp", max_iter=1))
    ctl = (HoverController if compiled else _reference_controller)(airframe, cfg, families)
    x = trim(airframe, None, 1.0).x0.copy()
    x[3] = math.radians(-2.9)
    outs = [_step(ctl, x) for _ in range(8)]
    assert ctl.counters.qp_failures >= 1
    assert any(o.fallback for o in outs)
    for o in outs:
        assert np.all(np.isfinite(o.u)) and np.all(o.u >= 0) and np.all(o.u <= o.u_max + 1e-12)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_status_change_forces_an_immediate_resolve(airframe, families, compiled):
    ctl = (HoverController if compiled else _reference_controller)(airframe, ControllerConfig(), families)
    x = trim(airframe, None, 1.0).x0
    _step(ctl, x)
    out = _step(ctl, x, FailureStatus(1, 0.33))
    assert out.solved


def test_presets_load_and_unknown_preset_is_refused():
    paper = load_preset("paper")
    cfg = controller_config(paper)
    assert cfg.mpc.q_diag[3] == 20000.0**2 and cfg.mpc.r_diag[0] == pytest.approx(0.01)
    assert cfg.mpc.horizon == 20 and cfg.mpc.control_horizon == 4
    assert controller_config({**paper, "MPC_MODE": 1}).mpc.adaptive is False
    with pytest.raises(PresetError):
        load_preset("nope")


# ---- the compiled step against the reference step -------------------------------------------------------


def _seeded_session(airframe, n_steps: int, seed: int):
    """Inputs of a seeded session: (x (18,), status, event) per step. The state random-walks around the
    trim of the current status (rates, speeds, angles, position, rotor speeds, the failed rotor far
    enough below its power-limited speed for rho to hit the cap); the status changes every ~150 steps
    (healthy, motor 1 at 33%, motor 4 at 66%, motor 2 at 0%: rho up to 4, the grid's end) and is passed
    as a fresh but equal object as often as not; a few measurements have a NaN or an inf; events are
    set_hold and reset calls."""
    rng = np.random.default_rng(seed)
    statuses = [HEALTHY, FailureStatus(1, 0.33), FailureStatus(4, 0.66), FailureStatus(2, 0.0)]
    trims = {st: trim(airframe, st.motor, st.power_fraction) for st in statuses}
    k_status = 0
    x = trims[statuses[0]].x0.copy()
    for k in range(n_steps):
        if k > 0 and k % 150 == 0:
            k_status = (k_status + 1) % len(statuses)
            x = trims[statuses[k_status]].x0.copy()
        st = statuses[k_status]
        x[0:3] += rng.normal(size=3) * 0.004
        x[3:6] += rng.normal(size=3) * 0.002
        x[6:9] += rng.normal(size=3) * 0.001
        x[9:12] += rng.normal(size=3) * 0.004
        x[12:18] += rng.normal(size=6) * 0.5
        if st.motor is not None and rng.random() < 0.2:
            x[11 + st.motor] -= 15.0  # below n_f: rho capped at 1 + 3 (1 - r)
        xs = x.copy()
        if rng.random() < 0.01:
            xs[rng.integers(18)] = np.nan if rng.random() < 0.5 else np.inf
        event = None
        if k % 97 == 40:
            event = ("hold", tuple(rng.normal(size=4) * 0.5))
        elif k == 333:
            event = ("reset", ())
        yield xs, (st if rng.random() < 0.5 else dataclasses.replace(st)), event


def _assert_same_output(a: ControlOutput, b: ControlOutput) -> None:
    # Everything before the QP is bit-identical; u carries the QP optimum's rounding.
    assert (a.rho, a.rho_clamped, a.solved, a.fallback, a.qp_status) == (b.rho, b.rho_clamped, b.solved,
                                                                          b.fallback, b.qp_status)
    for name in ("u_max", "u0", "dx_ref"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.u.shape == b.u.shape == (6,) and a.dx_ref.shape == (18,)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
    assert np.all(np.isfinite(a.u)) and np.all(a.u >= 0.0) and np.all(a.u <= a.u_max)


@pytest.mark.parametrize("preset, mode", [("paper", 0.0), ("paper", 1.0), ("calibrated", 0.0)],
                         ids=["paper_adaptive", "paper_conventional", "calibrated_adaptive"])
def test_compiled_step_matches_the_reference_step_over_a_seeded_session(airframe, families, preset, mode):
    values = load_preset(preset)
    values["MPC_MODE"] = mode
    cfg = controller_config(values)
    fast = HoverController(airframe, cfg, families)
    ref = _reference_controller(airframe, cfg, families)
    assert fast.kernels is ck.COMPILED and ref.kernels is ck.REFERENCE
    assert fast.mpc.kernels is mk.COMPILED and ref.mpc.kernels is mk.REFERENCE
    for x, status, event in _seeded_session(airframe, 1200, seed=int(7 + mode)):
        for ctl in (fast, ref):
            if event is not None and event[0] == "hold":
                ctl.set_hold(HoldPoint(*event[1]))
            elif event is not None:
                ctl.reset()
        _assert_same_output(_step(fast, x, status), _step(ref, x.copy(), status))
    assert dataclasses.asdict(fast.counters) == dataclasses.asdict(ref.counters)
    assert dataclasses.asdict(fast.mpc.stats) == dataclasses.asdict(ref.mpc.stats)
    c = fast.counters
    assert c.bad_measurements > 0 and c.rebuilds > 4 and c.solves > 250, c
    assert fast.mpc.stats.active_set_solves > 0


def test_compiled_step_matches_the_reference_on_a_recorded_case3_closed_loop(airframe, families):
    """Case 3 (motor 1 at 33%, gust) for 2 s in the in-process harness with the reference controller,
    its (state, status) inputs recorded; the compiled controller, fed the same inputs, gives the same
    outputs step by step."""
    from sitl.harness import run_closed_loop
    from sitl.scenario import load_scenario

    cfg = controller_config(load_preset("paper"))
    ref = _reference_controller(airframe, cfg, families)
    record: list = []
    outputs: list = []
    ref_update = ref.update

    def recording_update(t_s, x, status, u_max):
        out = ref_update(t_s, x, status, u_max)
        record.append((t_s, np.array(x, dtype=float), status, np.array(u_max)))
        outputs.append(out)
        return out

    ref.update = recording_update  # type: ignore[method-assign]
    run_closed_loop(load_scenario("case3"), ref, airframe, duration_s=2.0)
    fast = HoverController(airframe, cfg, families)
    fast.set_hold(ref.hold)
    for (t_s, x, status, u_max), out in zip(record, outputs, strict=True):
        _assert_same_output(fast.update(t_s, x, status, u_max), out)
    assert dataclasses.asdict(fast.counters) == dataclasses.asdict(ref.counters)
    assert fast.counters.rebuilds > 10 and fast.mpc.stats.active_set_solves == fast.counters.solves


def test_compiled_step_takes_read_only_and_strided_states_and_refuses_a_wrong_shape(airframe, families):
    x = trim(airframe, 1, 0.33).x0
    st = FailureStatus(1, 0.33)
    strided = np.zeros(36)
    strided[::2] = x
    ro = x.copy()
    ro.setflags(write=False)
    outs = []
    for xin in (ro, strided[::2], x.tolist()):
        ctl = HoverController(airframe, ControllerConfig(), families)
        outs.append(ctl.update(0.0, xin, st, InputLimits(airframe).u_max(st, x)))
    for o in outs[1:]:
        _assert_same_output(o, outs[0])
    with pytest.raises(ValueError, match="shape"):
        HoverController(airframe, ControllerConfig(), families).update(0.0, np.zeros(19), st, np.ones(6))


def test_fast_control_output_constructor_builds_the_same_frozen_dataclass():
    v = np.arange(6.0)
    args = (v, v + 1, v + 2, 2.5, True, np.zeros(18), True, False, "ACTIVE_SET_KKT", False)
    a, b = _control_output(*args), ControlOutput(*args)
    assert type(a) is ControlOutput and repr(a) == repr(b)
    assert [f.name for f in dataclasses.fields(a)] == list(vars(a))
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.rho = 1.0  # type: ignore[misc]


def test_set_hold_moves_x0_and_refuses_non_finite_points_even_when_repeated(airframe, families):
    x = trim(airframe, None, 1.0).x0.copy()
    x[9:12] = (1.0, 2.0, 3.0)
    ctl = HoverController(airframe, ControllerConfig(), families)
    ctl.set_hold(HoldPoint(1.0, 2.0, 3.0, 0.0))
    ctl.set_hold(HoldPoint(1.0, 2.0, 3.0, 0.0))  # unchanged: the fast return
    out = _step(ctl, x)
    assert out.u == pytest.approx(trim(airframe, None, 1.0).u0, abs=1e-6)
    for _ in range(2):
        with pytest.raises(ValueError, match="finite"):
            ctl.set_hold(HoldPoint(math.nan, 2.0, 3.0, 0.0))
    ctl.set_hold(HoldPoint(0.0, 0.0, 0.0, 0.0))
    assert _step(ctl, x).dx_ref[2] != 0.0  # 3 m above the hold point: a vertical-speed reference
