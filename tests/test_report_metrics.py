"""What the results report measures: motor power by the paper's eq. (10) beside the shaft power, the adaptive
MPC's gain per Table 5 channel, and the energy block of a run (sitl.metrics, gcs_tools.paper_report)."""

from __future__ import annotations

import numpy as np
import pytest

from evtol.airframe import load_airframe
from evtol.frames import X_ROTOR
from sitl.paper_targets import FAILURE_CHANNELS, PAPER_TABLE5, adaptive_gain
from sitl.paper_targets import paper_rmse as _paper_rmse
from sitl.run import run_case


def test_peak_motor_power_is_eq10_of_the_rotor_speeds_beside_the_shaft_power():
    res, m = run_case("case3", "ampc", "nonlinear", 1.0, "paper")
    n_h = load_airframe().hover_speed_rad_s
    pct = 100.0 * (res.x[:, X_ROTOR] / n_h) ** 3
    k, i = np.unravel_index(np.argmax(pct), pct.shape)
    assert m["peak_motor_power_eq10_pct"] == pytest.approx(pct[k, i], rel=1e-12)
    assert m["peak_power_eq10_motor"] == i + 1
    # The shaft power reads the assumed 200% cap while some rotor saturates at or above hover speed; the
    # rotor's own power by eq. (10) stays below it.
    assert m["peak_motor_power_pct"] == pytest.approx(200.0) and m["peak_motor_power_eq10_pct"] < 190.0
    # Before the failure the aircraft hovers: eq. (10) is 100% on every rotor at t = 0.
    assert pct[0] == pytest.approx(np.full(6, 100.0), rel=1e-9)


def test_the_papers_adaptive_gain_is_51_percent_on_the_failure_driven_channels_and_8_8_on_the_sum():
    g = adaptive_gain(_paper_rmse("case3"), _paper_rmse("case3_mpc"))
    a, c = PAPER_TABLE5["case3"], PAPER_TABLE5["case3_mpc"]
    assert g["failure_sum"][1] == pytest.approx(c["vx"] + c["vy"] + c["vz"] + c["roll"])
    assert FAILURE_CHANNELS == ("vx_m_s", "vy_m_s", "vz_m_s", "roll_rate_deg_s")
    assert g["failure_sum"][0] == pytest.approx(a["vx"] + a["vy"] + a["vz"] + a["roll"])
    assert g["failure_sum"][2] == pytest.approx(51.1, abs=0.1)  # (0.2720 - 0.1329) / 0.2720
    assert g["sum"][2] == pytest.approx(8.77, abs=0.02)  # the paper's headline number
    assert g["pitch_rate_deg_s"][2] < 0 and g["yaw_rate_deg_s"][2] < 0  # the adaptive one is worse on these two
    zero = adaptive_gain({k: 0.0 for k in g if k != "failure_sum"}, {k: 0.0 for k in g if k != "failure_sum"})
    assert zero["sum"][2] is None


def test_a_failure_raises_the_hover_power_as_the_trim_says_and_costs_endurance():
    _, m = run_case("case3", "ampc", "nonlinear", 6.0, "paper")
    e = m["energy"]
    assert e["hover_power_before_kW"] == pytest.approx(404.2, abs=0.1)
    assert e["hover_power_increase_pct"] == pytest.approx(5.43, abs=0.5)  # the failure's trim: +5.43%
    assert e["endurance_before_min"] == pytest.approx(21.10, abs=0.02)
    assert 0.0 < e["endurance_lost_min"] < 1.5 and e["energy_used_Wh"] > 0.0
    _, m1 = run_case("case1", "ampc", "nonlinear", 6.0, "paper")  # no failure: nothing lost but the drift
    assert abs(m1["energy"]["endurance_lost_min"]) < 0.01
