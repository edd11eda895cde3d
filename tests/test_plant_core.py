"""The plant core's fused step (one compiled call per step) and its cached available power are the
same arithmetic as the separate functions they replace: bit-identical states, limits and flags."""

from __future__ import annotations

import numpy as np

from evtol.airframe import load_airframe
from evtol.dynamics import P_UCAP, esc_apply, input_limit, rk4_step
from evtol.frames import ROTOR_SPEED
from sitl.esc import MotorFailure, available_power_W
from sitl.plant_core import FLAG_POWER_LIMIT, FLAG_TORQUE_LIMIT, NonlinearPlant, PlantConfig, specific_force_B


def _flags(u_cmd: np.ndarray, n: np.ndarray, p_avail: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The limit flags in numpy (the plant's implementation before it was compiled): the reference."""
    umax = input_limit(n, p_avail, p)
    out = np.zeros(6, dtype=int)
    limited = u_cmd > umax
    out[limited & (umax < p[P_UCAP])] |= FLAG_POWER_LIMIT
    out[limited & (umax >= p[P_UCAP])] |= FLAG_TORQUE_LIMIT
    return out


def test_fused_step_and_cached_power_equal_the_separate_functions_bit_for_bit():
    af = load_airframe()
    failures = (MotorFailure(1, 0.33, at_s=0.01, ramp_s=0.02), MotorFailure(3, 0.5, at_s=0.05))
    cfg = PlantConfig(airframe=af, failures=failures, pitch_rate_rad_s=0.05, altitude_m=100.0)
    pl = NonlinearPlant(cfg)
    rng = np.random.default_rng(1)
    s = pl.s.copy()
    limited = 0
    for k in range(150):
        if k == 100:  # an injection and a restore invalidate the cache
            pl.inject(MotorFailure(5, 0.0, at_s=pl.t_s))
            failures = (*failures, MotorFailure(5, 0.0, at_s=pl.t_s))
        if k == 120:
            pl.restore(1)
            failures = tuple(f for f in failures if f.motor != 1)
        u = af.hover_input_rad_s2 * (1.0 + 0.6 * rng.standard_normal(6))
        p_avail = available_power_W(af, failures, k * cfg.dt_s)
        assert np.array_equal(pl.available_power_W(), p_avail), k
        u_applied = esc_apply(u, s[ROTOR_SPEED], p_avail, pl.p)
        flags = _flags(u, s[ROTOR_SPEED], p_avail, pl.p)
        u_max = input_limit(s[ROTOR_SPEED], p_avail, pl.p)
        s = rk4_step(s, u, p_avail, pl.p, cfg.dt_s)
        pl.step(u)
        n, u_max_got, u_applied_got = pl.applied()
        assert np.array_equal(pl.s, s), k
        assert np.array_equal(u_applied_got, u_applied) and np.array_equal(u_max_got, u_max), k
        assert np.array_equal(pl.telemetry().flags, flags), k
        assert np.array_equal(pl.specific_force_B(), specific_force_B(s, u_applied, pl.p)), k
        limited += int(np.any(flags))
    assert limited > 10  # the limits and flags were exercised


def test_specific_force_follows_a_replaced_state():
    af = load_airframe()
    pl = NonlinearPlant(PlantConfig(airframe=af, altitude_m=50.0))
    pl.step(np.full(6, af.hover_input_rad_s2))
    s = pl.s.copy()
    s[3] = 5.0  # fly forward: drag changes the specific force
    pl.s = s
    assert np.array_equal(pl.specific_force_B(), specific_force_B(s, pl.applied()[2], pl.p))
