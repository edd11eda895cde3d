"""python -m sitl.campaign: many failure cases in process, one CSV row of metrics per run."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

from sitl import campaign


def test_campaign_runs_every_combination_and_writes_one_row_per_run(tmp_path, capsys):
    out = tmp_path / "c.csv"
    assert campaign.main(["--motors", "1,4", "--powers", "0.33", "--duration", "0.5", "--jobs", "1", "--healthy",
                          "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["runs"] == 3
    rows = list(csv.DictReader(out.open()))
    assert [(r["motor"], r["power"]) for r in rows] == [("1", "0.33"), ("4", "0.33"), ("0", "1.0")]
    assert all(float(r["rmse_sum"]) > 0 for r in rows)
    # The same physics and controller as sitl.run: the healthy row with the -2.9 deg/s gust is case 1.
    from sitl.run import run_case

    _, m = run_case("case1", duration_s=0.5)
    assert float(rows[2]["rmse_sum"]) == m["rmse"]["sum"]


def test_campaign_refuses_bad_arguments_with_one_line():
    for args in (["--motors", "7"], ["--powers", "1.5"], ["--controllers", "pid"], ["--duration", "-1"]):
        p = subprocess.run([sys.executable, "-m", "sitl.campaign", *args], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, args
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
