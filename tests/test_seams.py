"""The seams a researcher uses: any controller (shipped or your own class) and any scenario file, selected the
same way in python -m sitl.run, python -m sitl.campaign and python -m autopilot."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from autopilot.control import Controller, ControllerContext, ControllerSpecError, controller_factory, make_controller
from sitl.run import run_case
from sitl.scenario import ScenarioError, load_scenario
from tests.procs import REPO, stack, wait

EXAMPLE = "examples.my_controller:MyController"


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("spec", ["lqr", EXAMPLE, "examples/my_controller.py:MyController"])
def test_the_lqr_baseline_and_the_example_controller_recover_case3_in_process(spec):
    res, m = run_case("case3", spec, duration_s=10.0)
    assert m["recovered"], m
    assert m["altitude_loss_m"] < 0.1 and m["input_limit_violation_rad_s2"] <= 1e-9
    assert np.all(np.isfinite(res.u))


def test_the_lqr_has_a_gain_for_a_total_loss_of_every_motor_or_says_why_and_holds_the_trim(airframe, monkeypatch):
    """At power 0 the failed rotor is uncontrollable and, stopped, on the unit circle: solve_discrete_are raised
    for motors 2, 5 and 6 (found by the campaign report: sitl.run exited with a traceback). The design then
    drops that rotor (its gain row and column zero); when no gain can be found the controller holds the trim
    input and reports a fallback on every step."""
    import autopilot.lqr as lqr
    from evtol.frames import X_ROTOR
    from evtol.messages import FailureStatus

    ctx = ControllerContext(airframe)
    ctl = lqr.LqrController(ctx)
    solved = 0
    for motor in range(1, 7):
        g = ctl.gain(FailureStatus(motor, 0.0))  # never raises
        assert np.all(np.isfinite(g.K)), motor
        if g.note:
            assert "no LQR gain" in g.note and not np.any(g.K), motor
            continue
        solved += 1
        assert g.closed_loop_spectral_radius <= 1.0 + 1e-9, motor
        if not np.any(g.K[motor - 1]):  # the reduced design
            assert not np.any(g.K[:, list(lqr.LQR_STATES).index(X_ROTOR.start + motor - 1)]), motor
    assert solved >= 4  # measured: 5 of 6 (motor 4's trim defeats both designs)

    def no_solution(*a):
        raise np.linalg.LinAlgError("Failed to find a finite solution.")

    monkeypatch.setattr(lqr, "lqr_gain", no_solution)
    ctl = lqr.LqrController(ctx)
    status = FailureStatus(2, 0.0)
    g = ctl.gain(status)
    assert "no LQR gain" in g.note and not np.any(g.K)
    u_max = np.full(6, 200.0)
    u_max[1] = 0.0
    out = ctl.update(0.0, g.x0, status, u_max)
    assert out.fallback and "no LQR gain" in out.qp_status
    assert np.array_equal(out.u, np.clip(g.u0, 0.0, u_max)) and ctl.fallback_steps == 1


def test_every_shipped_controller_and_a_user_class_is_a_controller(airframe):
    ctx = ControllerContext(airframe)
    for spec in ("ampc", "mpc", "lqr", EXAMPLE):
        assert isinstance(make_controller(spec, ctx), Controller), spec
    for bad, why in (("nope", "unknown controller"), ("examples.my_controller:Nope", "has no Nope"),
                     ("no_such_module_x:C", "cannot import"), ("missing_file.py:C", "no file"),
                     ("evtol.messages:FailureStatus", "has no update")):
        with pytest.raises(ControllerSpecError, match=why):
            controller_factory(bad)


def test_sitl_run_takes_a_controller_class_and_a_scenario_file(tmp_path):
    sc = tmp_path / "my_case.toml"
    sc.write_text('description = "motor 4 at half power, a roll gust"\nduration_s = 3.0\nroll_rate_deg_s = 2.0\n'
                  '[[failures]]\nmotor = 4\npower = 0.5\nat_s = 0.5\n')
    r = _cli("-m", "sitl.run", "--case", str(sc), "--controller", EXAMPLE, "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["case"] == "my_case" and m["controller"] == EXAMPLE and m["sim_s"] == pytest.approx(3.0)
    assert m["altitude_loss_m"] < 0.1


@pytest.mark.parametrize("text, key", [
    ("duration_s = 3.0\npitch_rat_deg_s = 1.0\n", "pitch_rat_deg_s"),
    ("[[failures]]\nmotor = 1\npowr = 0.3\n", "powr"),
    ("[[failures]]\nmotor = 9\npower = 0.3\n", "motor"),
    ("duration_s = \"long\"\n", "duration_s"),
    ("duration_s = -1.0\n", "duration_s"),
])
def test_a_bad_scenario_file_exits_2_with_one_line_naming_the_key(tmp_path, text, key):
    sc = tmp_path / "bad.toml"
    sc.write_text(text)
    with pytest.raises(ScenarioError, match=key) as err:
        load_scenario(str(sc))
    assert "bad.toml" in str(err.value) and "\n" not in str(err.value)
    if key == "pitch_rat_deg_s":  # the CLI once (each run starts a Python): exit 2, one line on stderr
        r = _cli("-m", "sitl.run", "--case", str(sc))
        assert r.returncode == 2 and r.stdout == ""
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and key in lines[0] and "bad.toml" in lines[0], r.stderr


def test_a_bad_controller_exits_2_with_one_line_in_every_entry_point():
    for argv in (["-m", "sitl.run", "--case", "case3", "--controller", "nope"],
                 ["-m", "sitl.campaign", "--controllers", "ampc,nope"],
                 ["-m", "autopilot", "--controller", "nope", "--no-gcs"]):
        r = _cli(*argv, timeout=120)
        assert r.returncode == 2, (argv, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "nope" in r.stderr, (argv, r.stderr)


@pytest.mark.parametrize("spec", [EXAMPLE, "lqr"])
def test_a_user_controller_and_the_lqr_fly_case3_over_the_two_processes_as_in_process(tmp_path, spec):
    """python -m autopilot --controller SPEC with the plant in lockstep: the same trajectory as the in-process
    run with the fault detector (the links' float32 rounding apart)."""
    metrics_path = tmp_path / "m.json"
    with stack() as st:
        plant = st.plant("--case", "case3", "--duration", "4", "--speed-factor", "max",
                         "--metrics-json", str(metrics_path), log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "2", "--controller", spec, log=tmp_path / "ap.log")
        assert wait(plant, 300) == 0, (tmp_path / "ap.log").read_text()[-2000:]
    m = json.loads(metrics_path.read_text())
    _, ref = run_case("case3", spec, duration_s=4.0, detector=True)
    assert m["link"]["commands_lost"] == 0
    for ch in ("vy_m_s", "vz_m_s", "pitch_rate_deg_s", "yaw_rate_deg_s", "sum"):
        assert m["rmse"][ch] == pytest.approx(ref["rmse"][ch], rel=1e-3), ch
    assert m["altitude_loss_m"] < 0.1
