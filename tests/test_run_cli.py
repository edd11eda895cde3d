"""python -m sitl.run: the exact interface other issues and users rely on."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sitl import run as run_mod


def test_run_json_has_the_documented_keys(capsys):
    assert run_mod.main(["--case", "case3", "--duration", "0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("case", "controller", "sim_s", "wall_s", "rmse", "peak_motor_power_pct", "peak_power_motor",
                "max_abs_vy_m_s", "max_abs_vz_m_s", "altitude_loss_m", "settle_time_s", "recovered",
                "qp_failures", "solve_ms"):
        assert key in out
    assert set(out["rmse"]) == {"vx_m_s", "vy_m_s", "vz_m_s", "pitch_rate_deg_s", "roll_rate_deg_s",
                                "yaw_rate_deg_s", "sum"}
    assert set(out["solve_ms"]) >= {"median", "p99"}
    assert out["sim_s"] == pytest.approx(0.5)


def test_run_out_dir_writes_series_and_figures(tmp_path, capsys):
    assert run_mod.main(["--case", "fig5", "--duration", "0.3", "--out", str(tmp_path), "--json"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert "fig5_ampc_nonlinear.csv" in names
    assert sum(n.endswith(".png") for n in names) >= 5
    header = (tmp_path / "fig5_ampc_nonlinear.csv").read_text().splitlines()[0]
    assert header.startswith("t_s,vx_m_s,vy_m_s")


@pytest.mark.parametrize(
    "args, words",
    [(["--case", "nope"], ["case1", "case6", "fig5"]), (["--case", "case1", "--controller", "pid"], ["ampc", "mpc"]),
     (["--case", "case1", "--plant", "x"], ["nonlinear", "lpv"]), (["--case", "case1", "--duration", "-1"], [])],
)
def test_bad_arguments_exit_nonzero_with_one_line_listing_valid_names(args, words):
    p = subprocess.run([sys.executable, "-m", "sitl.run", *args], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr
    for w in words:
        assert w in lines[0]
