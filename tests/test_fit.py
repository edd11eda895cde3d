"""sitl.fit and its pieces: the yaw-model switch, the fit parameters, the targets' residuals, a reduced fit
(seeded, reproducible, writing loadable files) and the packaged paper-fit airframe and preset."""

from __future__ import annotations

import json
import math
import tomllib
from importlib import resources

import numpy as np
import pytest

from autopilot.config import load_preset, preset_names
from evtol.airframe import AirframeError, airframe_names, load_airframe
from evtol.dynamics import pack_params, plant_derivative
from evtol.frames import N_PLANT_STATES, S_N1
from sitl import fit
from sitl.fit_model import PARAMS, TRIM_BOUND_PCT, configure, today_values, trim_deviation_pct
from sitl.paper_targets import Target, targets


def _yaw_accel(af, n: np.ndarray, u: np.ndarray) -> float:
    s = np.zeros(N_PLANT_STATES)
    s[6] = 1.0  # level attitude (qw)
    s[S_N1:S_N1 + 6] = n
    return float(plant_derivative(s, u, pack_params(af))[12])


def test_the_yaw_model_is_a_share_of_the_spin_up_reaction_between_drag_and_reaction():
    af = load_airframe()
    n = np.array([100.0, 101.0, 99.0, 100.5, 98.0, 102.0])
    u = np.array([90.0, 60.0, 120.0, 80.0, 100.0, 70.0])  # far from K n^2: spinning up and down
    react, drag, both = (_yaw_accel(af.replace(torque_reaction=f), n, u) for f in (1.0, 0.0, 0.5))
    assert react != pytest.approx(drag, rel=1e-3)
    assert both == pytest.approx(0.5 * (react + drag), rel=1e-12)
    u_trim = af.resistant_coefficient_1_rad * n**2  # in a trim the three models agree
    vals = [_yaw_accel(af.replace(torque_reaction=f), n, u_trim) for f in (1.0, 0.0, 0.3)]
    assert vals[1] == pytest.approx(vals[0], rel=1e-12) and vals[2] == pytest.approx(vals[0], rel=1e-12)


def test_the_yaw_share_outside_zero_to_one_is_refused():
    with pytest.raises(AirframeError, match="torque_reaction"):
        load_airframe().replace(torque_reaction=1.5)


def test_today_s_values_give_the_default_airframe_and_table_4():
    af, params = configure(today_values())
    assert af == load_airframe()
    assert params["MPC_Q_PITCHRT"] == 20000.0**2 and params["MPC_Q_VX"] == 1.0
    assert trim_deviation_pct(af) < TRIM_BOUND_PCT


@pytest.mark.parametrize("p", PARAMS, ids=lambda p: p.name)
def test_each_fit_parameter_maps_zero_to_one_onto_its_range_and_back(p):
    assert p.value(0.0) == pytest.approx(p.lower) and p.value(1.0) == pytest.approx(p.upper)
    assert p.z(p.value(0.37)) == pytest.approx(0.37)
    assert p.value(-1.0) == pytest.approx(p.lower) and p.value(2.0) == pytest.approx(p.upper)


def test_target_residuals_are_relative_one_sided_and_capped():
    eq = Target("a", "a", 2.0, "m/s", 2.0)
    assert eq.residual(3.0) == pytest.approx(0.5, rel=1e-3) and eq.met(3.0) is None
    at_most = Target("b", "b", 5.0, "s", 5.0, kind="at_most")
    assert at_most.residual(4.0) == 0.0 and at_most.residual(10.0) > 0.9 and at_most.met(4.0)
    assert not at_most.met(math.inf) and at_most.residual(math.inf) == pytest.approx(10.0)
    bounded = Target("c", "c", 1.0, "1", 1.0, bound=0.2, relative=True)
    assert bounded.met(1.19) and not bounded.met(1.21) and not bounded.met(math.nan)
    assert abs(eq.residual(1e9)) <= 10.0


def test_held_out_cases_are_not_among_the_fit_s_targets():
    chosen = fit.fit_targets(("case2", "case6"))
    assert chosen and all(not t.column.startswith(("case2", "case6")) for t in chosen)
    assert len(chosen) < len(targets())
    assert ("case2", "ampc", "nonlinear") not in fit.runs_for(chosen)
    assert ("case3", "mpc", "nonlinear") in fit.runs_for(chosen)


def _reduced_fit(tmp_path, name: str) -> dict:
    out = tmp_path / name
    rc = fit.main(["--params", "q_rate_scale,yaw_reaction", "--runs", "case1/ampc/nonlinear", "--duration", "1",
                   "--samples", "2", "--max-nfev", "3", "--jobs", "1", "--seed", "7", "--write", "--root", str(out)])
    assert rc == 0
    return json.loads((out / "docs" / "fit" / "fit.json").read_text())


def test_a_reduced_fit_is_reproducible_lowers_the_cost_and_writes_loadable_files(tmp_path):
    a = _reduced_fit(tmp_path, "a")
    b = _reduced_fit(tmp_path, "b")
    assert a["params"] == b["params"] and a["cost_fit"] == b["cost_fit"]
    assert a["cost_fit"] <= a["cost_today"]
    assert a["evaluations"] >= 3 and a["seed"] == 7 and a["command"].startswith("python -m sitl.fit")
    af = load_airframe(tmp_path / "a" / "evtol" / "data" / "paper-fit.toml")
    expect, params = configure(a["params"])
    assert af == expect
    text = (tmp_path / "a" / "evtol" / "data" / "paper-fit.toml").read_text()
    assert tomllib.loads(text)["effects"]["torque_reaction"]["source"].startswith("fitted to the paper")
    preset = tomllib.loads((tmp_path / "a" / "autopilot" / "presets" / "paper-fit.toml").read_text())
    assert preset["params"] == pytest.approx(params)


def test_the_fit_refuses_an_unknown_parameter_or_case(capsys):
    for argv in (["--params", "mass"], ["--hold-out", "case9"], ["--runs", "case1/pid/nonlinear"]):
        assert fit.run_cli(lambda argv=argv: fit.main(argv)) == 2
    assert "unknown" in capsys.readouterr().err


@pytest.mark.skipif("paper-fit" not in airframe_names(), reason="no packaged paper-fit airframe yet")
def test_the_packaged_paper_fit_airframe_keeps_table_2_and_says_what_was_fitted():
    af = load_airframe("paper-fit")
    assert trim_deviation_pct(af) <= TRIM_BOUND_PCT
    base = tomllib.loads(resources.files("evtol.data").joinpath("hexa_evtol.toml").read_text())
    fitted = tomllib.loads(resources.files("evtol.data").joinpath("paper-fit.toml").read_text())
    for section, entries in base.items():
        for key, entry in entries.items():
            other = fitted[section][key]
            if other["value"] != entry["value"]:
                assert other["source"].startswith("fitted to the paper"), f"{section}.{key}"
    assert "paper-fit" in preset_names() and load_preset("paper-fit")


def test_packaged_airframes_load_by_name_and_a_path_still_loads_a_file(tmp_path):
    assert "hexa_evtol" in airframe_names()
    assert load_airframe("hexa_evtol") == load_airframe()
    path = tmp_path / "mine.toml"
    path.write_text(resources.files("evtol.data").joinpath("hexa_evtol.toml").read_text())
    assert load_airframe(str(path)) == load_airframe()
    with pytest.raises(OSError):
        load_airframe("no-such-airframe")


def test_a_profile_from_a_fit_record_varies_one_parameter_and_refuses_bad_specs(tmp_path, capsys):
    record = tmp_path / "fit.json"
    record.write_text(json.dumps({"params": today_values(), "held_out": ["case2", "case6"]}))
    rc = fit.main(["--from", str(record), "--profile", "q_rate_scale=1,0.1", "--duration", "1", "--jobs", "1",
                   "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)["profiles"]["q_rate_scale"]
    assert [r["q_rate_scale"] for r in out] == [1.0, 0.1]
    assert out[0]["obs"]["t5.case1.pitch"] != out[1]["obs"]["t5.case1.pitch"]  # the weight moves the gust's RMSE
    assert all(len(r["recovered"]) == 9 for r in out)
    for argv in (["--from", str(record), "--profile", "mass=1"], ["--from", str(record), "--profile", "k_scale=a"],
                 ["--from", str(tmp_path / "none.json"), "--profile", "k_scale=1"],
                 ["--from", str(record), "--write"]):
        assert fit.run_cli(lambda argv=argv: fit.main(argv)) == 2
