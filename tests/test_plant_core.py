"""The plant core's fused step (one compiled call per step, sitl/plant_kernel.py) and its cached available power
are the same arithmetic as the separate functions they replace (the kernel's numpy reference): bit-identical
states, limits and flags."""

from __future__ import annotations

import numpy as np

from evtol.airframe import load_airframe
from sitl.esc import MotorFailure, available_power_W
from sitl.plant_core import NonlinearPlant, PlantConfig, specific_force_B
from sitl.plant_kernel import step_reference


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
        s, u_max, u_applied, flags, sf_B = step_reference(s, u, p_avail, pl.p, cfg.dt_s)
        pl.step(u)
        n, u_max_got, u_applied_got = pl.applied()
        assert np.array_equal(pl.s, s), k
        assert np.array_equal(u_applied_got, u_applied) and np.array_equal(u_max_got, u_max), k
        assert np.array_equal(pl.telemetry().flags, flags), k
        assert np.array_equal(pl.specific_force_B(), sf_B), k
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
