"""docs/results.md's side-by-side section (gcs_tools.paper_compare) and the report's configurations
(gcs_tools.paper_report, ``report --config``): from synthetic metrics, no simulation."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from gcs_tools import paper_compare as pc
from gcs_tools.__main__ import main
from gcs_tools.paper_report import ReportConfig, Suite, parse_config, select_configs
from sitl.paper_targets import (
    CHANNELS,
    COLUMNS,
    FIG5,
    FIG5_LPV,
    PAPER_FIG5_PEAK_VZ,
    PAPER_MAX_VY,
    PAPER_TABLE5,
    TAGS,
    targets,
)


def _metrics(rmse: dict, peak: float, motor: int, vy: float = 0.1, vz: float = 0.05, settle: float | None = 3.0):
    return {"rmse": dict(rmse), "peak_motor_power_eq10_pct": peak, "peak_power_eq10_motor": motor,
            "max_abs_vy_m_s": vy, "max_abs_vz_m_s": vz, "settle_time_s": settle}


def paper_like():
    """Metrics of a run that reproduces every published number exactly, and a fig5 result with rotors 1 and 6
    0.5 rad/s apart."""
    mets = {}
    for col, key in COLUMNS.items():
        p = PAPER_TABLE5[col]
        rmse = {mk: p[pk] for _, pk, mk in CHANNELS} | {"sum": p["sum"]}
        motor = TAGS.index(p["peak_rotor"].split("/")[0]) + 1
        mets[key] = _metrics(rmse, p["peak_pct"], motor, vy=PAPER_MAX_VY.get(key[0], 0.1))
    zero = {mk: 0.0 for _, _, mk in CHANNELS} | {"sum": 0.0}
    mets[FIG5] = _metrics(zero, 130.0, 1, vz=PAPER_FIG5_PEAK_VZ["nonlinear"], settle=4.0)
    mets[FIG5_LPV] = _metrics(zero, 130.0, 1, vz=PAPER_FIG5_PEAK_VZ["lpv"], settle=4.0)
    x = np.zeros((50, 19))
    x[:, 12:18] = 300.0
    x[:, 17] += np.linspace(0.0, 0.5, 50)  # rotor 6
    return mets, SimpleNamespace(x=x)


def _suite(name: str, mets: dict, fig5) -> Suite:
    return Suite(name, None if name != "paper-fit" else "paper-fit", name, {FIG5: fig5}, mets)


def test_the_states_rotor_slice_is_what_the_fake_fig5_fills():
    from evtol.frames import X_ROTOR

    assert np.arange(19)[X_ROTOR].tolist() == list(range(12, 18))


def test_a_run_that_reproduces_the_paper_has_zero_residuals_and_passes_every_target():
    mets, fig5 = paper_like()
    obs = pc.suite_observations(_suite("paper-fit", mets, fig5))
    for t in targets():
        if t.kind == "equal":
            r, kind = pc.residual(t, obs[t.name])
            assert r == pytest.approx(0.0, abs=1e-12), t.name
            assert kind == ("pt" if t.unit == "%" else "%" if t.paper else "abs"), t.name
    v = pc.verdicts(obs)
    assert v and all(x.ok for x in v) and not any(x.held_out for x in v)
    assert obs["fig5.rotor16_gap"] == pytest.approx(0.5)


def test_residuals_are_relative_where_the_paper_is_nonzero_absolute_where_zero_points_for_percentages():
    tg = {t.name: t for t in targets()}
    assert pc.residual(tg["t5.case1.vy"], 0.0913 * 1.5) == (pytest.approx(50.0), "%")
    assert pc.fmt_residual(tg["t5.case1.vy"], 0.0913 * 0.5) == "-50.0%"
    assert pc.residual(tg["t5.case1.vx"], 0.002) == (pytest.approx(0.002), "abs")  # paper 0.0
    assert pc.fmt_residual(tg["t5.case1.vx"], 0.002) == "Δ +0.0020"
    assert pc.fmt_residual(tg["peak.case3"], 170.1) == "+12.0 pt"  # paper 158.1%
    assert pc.fmt_residual(tg["t5.case1.vy"], float("nan")) == "-"
    assert pc.fmt_value(tg["fig5.settle_s"], float("inf")) == "not settled"


def test_side_by_side_has_a_row_per_target_and_per_peak_rotor_and_marks_the_held_out_columns():
    mets, fig5 = paper_like()
    worse = {k: dict(m, rmse=dict(m["rmse"])) for k, m in mets.items()}
    worse[COLUMNS["case5"]]["rmse"]["sum"] = 2 * PAPER_TABLE5["case5"]["sum"]
    worse[COLUMNS["case4"]]["peak_power_eq10_motor"] = 4  # ML; the paper's is FL/FR
    cols = [("paper-fit", pc.observe(mets, fig5)), ("paper", pc.observe(worse, fig5))]
    rows = pc.side_by_side_rows(cols, held_out=("case2", "case6"))
    assert len(targets()) == 42 + 7 + 7 + 3 + 2 + 3  # Table 5, sums, peaks, max V_y, fig5 (2 + settle), gap, gain
    assert len(rows) == len(targets()) + len(COLUMNS)
    assert all(len(r) == 3 + 2 * len(cols) for r in rows)
    by = {r[0]: r for r in rows}
    assert by["case5 Table 5 sum"][3:] == ["1.4054", "+0.0%", "2.8108", "+100.0%"]
    assert by["case4 peak power rotor, eq. (10)"][2:] == ["FL/FR", "FL", "match", "ML", "no match"]
    held = [r[0] for r in rows if "*(held out)*" in r[0]]
    assert held and all(r.startswith(("case2", "case6")) for r in held)
    assert "case2 Table 5 sum *(held out)*" in by and "case6 V_x RMSE *(held out)*" in by
    assert not any(r[0].startswith(("case1", "case3", "case4", "case5")) and "held out" in r[0] for r in rows)


def test_a_miss_on_a_fitted_column_and_a_miss_on_a_held_out_one_are_reported_apart():
    mets, fig5 = paper_like()
    mets[COLUMNS["case5"]]["rmse"]["sum"] *= 1.25  # 25% > 20%: MISS, fitted column
    mets[COLUMNS["case6"]]["peak_motor_power_eq10_pct"] += 10.5  # > 10 points: MISS, held out
    mets[COLUMNS["case3_mpc"]]["rmse"]["vy_m_s"] = 0.0  # the MPC beats the AMPC: gain below the paper's
    v = pc.verdicts(pc.observe(mets, fig5), held_out=("case2", "case6"))
    fitted = {x.label: x for x in v if not x.held_out}
    held = {x.label: x for x in v if x.held_out}
    s = next(x for k, x in fitted.items() if k.startswith("Table 5 sum"))
    assert not s.ok and "case5 +25.0%" in s.value and "case2" not in s.value and "case6" not in s.value
    assert "every fitted column" in s.label
    assert next(x for k, x in fitted.items() if k.startswith("Peak power by eq. (10)")).ok
    assert not next(x for k, x in fitted.items() if "failure-driven" in k).ok
    assert next(x for k, x in fitted.items() if "Rotors 1 and 6" in k).ok
    assert all(x.ok for k, x in fitted.items() if "V_z drop" in k)
    hs = next(x for k, x in held.items() if k.startswith("Table 5 sum"))
    assert hs.ok and "case2" in hs.value and "case6" in hs.value and "case5" not in hs.value
    hp = next(x for k, x in held.items() if k.startswith("Peak power by eq. (10)"))
    assert not hp.ok and "case6 +10.5 pt" in hp.value
    check = v[-1]
    assert check.held_out and not check.ok and "the check" in check.label


def test_fig5_misses_and_a_missing_run_are_misses_not_errors():
    mets, fig5 = paper_like()
    mets[FIG5]["max_abs_vz_m_s"] = 0.127 * 0.75  # 25% below
    fig5.x[:, 17] += 3.0  # rotors 1 and 6 now 3..3.5 rad/s apart
    del mets[COLUMNS["case1"]]
    v = {x.label: x for x in pc.verdicts(pc.observe(mets, fig5))}
    assert not v["fig5 max V_z drop within 20% of the paper's (nonlinear plant)"].ok
    assert v["fig5 max V_z drop within 20% of the paper's (lpv plant)"].ok
    assert not v["Rotors 1 and 6 within 2 rad/s of each other through fig5"].ok
    s = next(x for k, x in v.items() if k.startswith("Table 5 sum"))
    assert not s.ok and "case1 -" in s.value and "every column" in s.label


def test_the_section_compares_paper_fit_and_todays_with_the_held_out_check_or_says_paper_fit_is_absent():
    mets, fig5 = paper_like()
    bad = {k: dict(m, rmse=dict(m["rmse"])) for k, m in mets.items()}
    bad[COLUMNS["case2"]]["rmse"]["sum"] *= 3
    suites = [_suite("paper", bad, fig5), _suite("paper-fit", mets, fig5)]
    text = "\n".join(pc.section(suites, {"held_out": ["case2", "case6"], "params": {"K": 0.5},
                                         "command": "python -m sitl.fit", "wall_s": 12.0}))
    assert text.startswith("## Paper, paper-fit and today's side by side")
    head = next(line for line in text.splitlines() if line.startswith("| number |"))
    assert head.index("`paper-fit`") < head.index("today's")  # paper-fit first
    assert "#### The held-out columns" in text and "K = 0.5" in text and "python -m sitl.fit" in text
    held_table = text.split("#### The held-out columns")[1]
    assert "**MISS**" in held_table and "PASS" in held_table  # today's misses case2, paper-fit passes
    assert "not in this run" not in text and "absent" not in text

    alone = "\n".join(pc.section([_suite("paper", bad, fig5)], {"held_out": ["case2"]}, fit_available=False))
    assert "**The `paper-fit` configuration is absent" in alone and "today's only" in alone
    assert "held out" not in alone  # no split without the fitted configuration
    assert "**MISS**" in alone


def test_fit_json_is_read_and_a_bad_held_out_refused(tmp_path):
    assert pc.load_fit_info(tmp_path / "none.json") is None
    p = tmp_path / "fit.json"
    p.write_text(json.dumps({"held_out": ["case2", "case6"], "params": {}}))
    assert pc.load_fit_info(p)["held_out"] == ["case2", "case6"]
    p.write_text(json.dumps({"held_out": ["case9"]}))
    with pytest.raises(ValueError, match="held_out"):
        pc.load_fit_info(p)
    p.write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        pc.load_fit_info(p)


def test_configurations_parse_and_select():
    assert parse_config("mine=/tmp/a:b.toml:calibrated") == ReportConfig("mine", "/tmp/a:b.toml", "calibrated")
    assert parse_config("d=:paper") == ReportConfig("d", None, "paper")
    for bad, why in [("mine", "NAME=AIRFRAME:PRESET"), ("mine=hexa_evtol", "NAME=AIRFRAME:PRESET"),
                     ("=hexa_evtol:paper", "name"), ("a b=x:paper", "name"), ("m=hexa_evtol:", "no preset")]:
        with pytest.raises(ValueError, match=why):
            parse_config(bad)
    assert [c.name for c in select_configs(fit_available=False)] == ["paper", "calibrated"]
    d = select_configs(fit_available=True)
    assert d[-1] == ReportConfig("paper-fit", "paper-fit", "paper-fit")
    assert select_configs(["calibrated", "other"], fit_available=False) == [
        ReportConfig("calibrated", None, "calibrated"), ReportConfig("other", None, "other")]
    mine = ReportConfig("mine", "x.toml", "paper")
    assert select_configs(None, [mine], fit_available=True) == [mine]
    assert select_configs(["paper"], [mine], fit_available=False) == [ReportConfig("paper", None, "paper"), mine]
    with pytest.raises(ValueError, match="twice"):
        select_configs(["paper"], [ReportConfig("paper", "x.toml", "paper")])


@pytest.mark.parametrize("value", ["nocolon=hexa_evtol", "noequals", "x=hexa_evtol:"])
def test_report_refuses_a_malformed_config_with_a_clear_error(value, capsys, tmp_path):
    assert main(["report", "--config", value, "--docs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--config" in err and value in err and ("NAME=AIRFRAME:PRESET" in err or "preset" in err)
    assert not (tmp_path / "results.md").exists()


def test_report_refuses_an_unknown_preset_or_airframe_before_running(capsys, tmp_path):
    assert main(["report", "--config", "x=hexa_evtol:nosuchpreset", "--docs", str(tmp_path)]) == 2
    assert "unknown preset 'nosuchpreset'" in capsys.readouterr().err
    assert main(["report", "--config", f"x={tmp_path / 'missing.toml'}:paper", "--docs", str(tmp_path)]) == 2
    assert "configuration x: airframe" in capsys.readouterr().err
    assert not (tmp_path / "results.md").exists()


def test_the_energy_table_trims_the_suites_own_airframe(monkeypatch):
    import evtol.airframe
    from gcs_tools.paper_report import _energy

    real, seen = evtol.airframe.load_airframe, []

    def load(path=None):
        seen.append(path)
        return real(None)

    monkeypatch.setattr(evtol.airframe, "load_airframe", load)
    e = {"hover_power_before_kW": 404.2, "hover_power_after_kW": 420.0, "hover_power_increase_pct": 3.9,
         "energy_used_Wh": 240.0, "endurance_before_min": 21.1, "endurance_after_min": 20.3,
         "endurance_lost_min": 0.8}
    mets = {(c, "ampc", "nonlinear"): {"energy": e} for c in ("case1", "case2", "case3", "case4", "case5", "case6")}
    lines = _energy(Suite("mine", "/somewhere/mine.toml", "paper", {}, mets))
    assert seen and set(seen) == {"/somewhere/mine.toml"}  # case1 has no failure: no trim
    assert any(line.startswith("| case3 | FR, 33% |") and "+5.43" in line for line in lines)


def test_the_fit_tables_list_every_fitted_value_and_the_cost_of_each_yaw_model():
    from gcs_tools.paper_compare import fit_tables
    from sitl.fit_model import PARAMS, today_values

    fit = {"params": today_values() | {"k_scale": 1.25}, "today": today_values(), "free": ["k_scale"],
           "cost_today": 3.0, "cost_best_start": 2.5, "cost_fit": 2.0, "evaluations": 9, "trim_dev_pct": 0.1,
           "yaw_profile": [{"yaw_reaction": 0.0, "cost": 9.0, "recovered": {"a": False, "b": True}},
                           {"yaw_reaction": 1.0, "cost": 2.0, "recovered": {"a": True, "b": True}}]}
    text = "\n".join(fit_tables(fit))
    assert text.count("\n| `") == len(PARAMS)
    assert "| `k_scale` |" in text and "| 1.25 | 1 |" in text and "no (held at today's)" in text
    assert "| drag torque | 0 | 9.000 | 1 of 2 |" in text and "| motor torque reaction | 1 | 2.000 | 2 of 2 |" in text
    assert "fitted 2.000" in text
