"""Command-line contract of `python -m sitl.trim` and `python -m sitl.openloop` (issue 2, item 4).

The subprocess cases run concurrently (one module-scoped batch) so the import cost is paid in
parallel; every process has a timeout and is killed if it overruns.
"""

from __future__ import annotations

import json
import subprocess

import pytest

from evtol.cli import run_cli
from sitl import openloop as openloop_cli
from sitl import trim as trim_cli

TIMEOUT_S = 90.0

COMMANDS = {
    "trim_motor_7": ["-m", "sitl.trim", "--motor", "7", "--power", "0.5"],
    "trim_power_negative": ["-m", "sitl.trim", "--motor", "1", "--power", "-0.1"],
    "trim_power_abc": ["-m", "sitl.trim", "--motor", "1", "--power", "abc"],
    "trim_json": ["-m", "sitl.trim", "--motor", "1", "--power", "0.33", "--json"],
    "openloop_json": ["-m", "sitl.openloop", "--motor", "1", "--power", "0.33", "--duration", "10", "--json"],
}


@pytest.fixture(scope="module")
def runs(venv_python, repo_root) -> dict[str, subprocess.CompletedProcess]:
    procs = {
        name: subprocess.Popen(
            [venv_python, *args], cwd=repo_root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for name, args in COMMANDS.items()
    }
    results = {}
    try:
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=TIMEOUT_S)
            results[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return results


@pytest.mark.parametrize(
    ("name", "must_say"),
    [("trim_motor_7", "motor"), ("trim_power_negative", "[0, 1]"), ("trim_power_abc", "'abc'")],
)
def test_bad_trim_argument_exits_nonzero_with_one_line_and_no_traceback(runs, name, must_say):
    r = runs[name]
    assert r.returncode != 0
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert must_say in lines[0]
    assert lines[0].startswith("python -m sitl.trim: error:")


def test_python_m_sitl_trim_json_prints_one_object_with_table2_speeds(runs):
    r = runs["trim_json"]
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    speeds = out["rotor_speeds_rad_s"]
    expected = [69.6, 113.2, 113.2, 113.2, 113.2, 69.6]  # paper Table 2, model 3
    assert all(abs(s - e) / e < 0.005 for s, e in zip(speeds, expected, strict=True))
    assert len(out["u0_rad_s2"]) == 6 and len(out["motor_power_pct"]) == 6


def test_openloop_failed_rotor_decays_to_the_eq12_speed_and_attitude_diverges(runs):
    r = runs["openloop_json"]
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    expected = out["expected_rad_s"]
    assert expected == pytest.approx(100.7 * 0.33 ** (1 / 3), rel=1e-9)
    assert abs(out["final_failed_rotor_speed_rad_s"] - expected) / expected < 0.005
    # No controller: the lost thrust and torque tip the aircraft over.
    assert max(out["max_abs_pitch_deg"], out["max_abs_roll_deg"]) > 30.0
    assert "series" not in out


# ---- in-process: the same parsers, no import cost -------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--motor", "1"],
        ["--motor", "0", "--power", "0.5"],
        ["--motor", "one", "--power", "0.5"],
        ["--motor", "1", "--power", "1.01"],
        ["--motor", "1", "--power", "nan"],
        ["--motor", "1", "--power", "0.5", "--bogus"],
    ],
)
def test_trim_parser_refuses_bad_arguments_with_one_line(capsys, argv):
    with pytest.raises(SystemExit) as info:
        trim_cli.main(argv)
    assert info.value.code != 0
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(
    "argv",
    [
        ["--motor", "1", "--power", "0.33", "--duration", "-1"],
        ["--motor", "1", "--power", "0.33", "--duration", "0"],
        ["--motor", "1", "--power", "0.33", "--duration", "inf"],
    ],
)
def test_openloop_parser_refuses_bad_durations_with_one_line(capsys, argv):
    with pytest.raises(SystemExit) as info:
        openloop_cli.main(argv)
    assert info.value.code != 0
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_openloop_refuses_an_overlong_duration_through_run_cli(capsys):
    code = run_cli(lambda: openloop_cli.main(["--motor", "1", "--power", "0.33", "--duration", "601"]))
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "600" in err


def test_missing_airframe_file_is_a_one_line_error(capsys, tmp_path):
    code = run_cli(lambda: trim_cli.main(["--motor", "1", "--power", "0.5", "--airframe", str(tmp_path / "no.toml")]))
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no.toml" in err


def test_openloop_human_output_shows_the_decay_and_the_divergence(capsys):
    assert openloop_cli.main(["--motor", "4", "--power", "0.66", "--duration", "2"]) == 0
    out = capsys.readouterr().out
    assert "eq. (12) equilibrium" in out and "attitude diverges" in out
