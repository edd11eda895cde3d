"""The paper's scenarios in the in-process closed loop (20 s each, nonlinear plant unless named).

Expected numbers from the paper are in comments; our plant is a reconstruction (docs/model.md), so
the tests assert the paper's qualitative claims and our recovery criteria, not its exact values.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from evtol.frames import X_ROTOR
from sitl.run import run_case


@functools.cache
def _run(case: str, controller: str = "ampc", plant: str = "nonlinear", preset: str = "paper"):
    return run_case(case, controller, plant, None, preset)


def _m(*args, **kw) -> dict:
    return _run(*args, **kw)[1]


def test_case3_front_right_33pct_recovers_within_10s():
    # Paper: stable within 10 s; Table 5 case 3 RMSE sum 1.0333.
    m = _m("case3")
    assert m["recovered"]
    assert m["settle_time_s"] is not None and m["settle_time_s"] < 10.0
    assert m["altitude_loss_m"] < 0.2
    assert m["qp_failures"] == 0


@pytest.mark.parametrize("case", ["case1", "case2", "case4", "case5", "case6"])
def test_every_paper_case_recovers_with_inputs_inside_their_limits(case):
    m = _m(case)
    assert m["recovered"], m
    assert m["settle_time_s"] < 10.0
    assert m["input_limit_violation_rad_s2"] <= 1e-9


def test_inputs_never_leave_zero_to_u_max_in_the_severe_case():
    res, m = _run("case3")
    assert np.all(res.u >= 0.0)
    assert np.all(res.u <= res.u_max_true + 1e-9)
    assert np.all(np.isfinite(res.u))


def test_fig5_vertical_speed_converges_within_5s_with_a_peak_of_the_papers_order():
    # Paper Fig. 5: V_z converges in 5 s; peak drop -0.127 m/s (rigid body), -0.119 m/s (LPV).
    m = _m("fig5")
    assert m["settle_time_s"] is not None and m["settle_time_s"] <= 5.0
    assert 0.0127 <= m["max_abs_vz_m_s"] <= 1.27


def test_fig5_lpv_plant_and_nonlinear_plant_differ_little():
    # Paper: 0.119 vs 0.127 m/s peak |V_z| (6%).
    nl, lpv = _m("fig5"), _m("fig5", plant="lpv")
    assert abs(nl["max_abs_vz_m_s"] - lpv["max_abs_vz_m_s"]) <= 0.1 * nl["max_abs_vz_m_s"]
    assert abs(nl["rmse"]["sum"] - lpv["rmse"]["sum"]) <= 0.1 * nl["rmse"]["sum"]


def test_fig5_failed_rotor_and_its_partner_end_at_the_table2_speed():
    res, _ = _run("fig5")
    n = res.x[-1, X_ROTOR]
    assert n[0] == pytest.approx(69.6, rel=0.005) and n[5] == pytest.approx(69.6, rel=0.005)
    assert np.all(np.abs(n[1:5] - 113.2) < 0.005 * 113.2)


def test_adaptive_mpc_beats_conventional_mpc_on_case3():
    # Paper: 8.77% lower RMSE sum with the adaptive model (Table 5: 1.0333 vs 1.1325).
    a, c = _m("case3"), _m("case3", "mpc")
    assert a["rmse"]["sum"] < c["rmse"]["sum"]


def test_vz_and_yaw_oscillations_grow_with_severity_and_case1_has_no_yaw_oscillation():
    m1, m2, m3 = _m("case1"), _m("case2"), _m("case3")
    assert m1["rmse"]["vz_m_s"] < m2["rmse"]["vz_m_s"] < m3["rmse"]["vz_m_s"]
    assert m1["rmse"]["yaw_rate_deg_s"] < 1e-6 < m2["rmse"]["yaw_rate_deg_s"] < m3["rmse"]["yaw_rate_deg_s"]


def test_peak_motor_power_grows_with_severity_with_the_calibrated_preset():
    # Paper: 108.9% -> 131.4% -> 158.1%. With Table 4's weights exactly our controller reaches the
    # 200% cap in all three (see docs/results.md); the calibrated preset shows the trend.
    pk = [_m(c, preset="calibrated")["peak_motor_power_pct"] for c in ("case1", "case2", "case3")]
    assert pk[0] < pk[1] < pk[2]
    assert [_m(c)["peak_motor_power_pct"] for c in ("case1", "case2", "case3")] == pytest.approx([200.0] * 3)
