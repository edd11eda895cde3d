"""python -m sitl.campaign: failure campaigns on dask.distributed (LocalClusters on 127.0.0.1, closed at the end),
every run on disk as it ends, resumable, retried once, bad input refused before anything starts; the report.

Runs are short (2 s simulated) so the module stays within about a minute on a loaded 2-core machine.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evtol.cli import run_cli
from sitl import campaign
from sitl.campaigns import engine, store
from sitl.campaigns.outcomes import classify, outcome_metrics
from sitl.campaigns.progress import Progress, format_duration
from sitl.campaigns.spec import AXIS, Campaign, Range, RunSpec, SpecError, load_campaign_file, parse_flag

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--motors", "1,4", "--powers", "0.33,0", "--duration", "2", "--healthy", "--no-progress"]


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl.campaign", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory) -> Path:
    """The small campaign on a LocalCluster of one worker: its results file."""
    out = tmp_path_factory.mktemp("one") / "c.csv"
    assert campaign.main([*SMALL, "--jobs", "1", "--out", str(out), "--deadline", "300"]) == 0
    return out


def test_a_small_campaign_on_a_loopback_local_cluster_writes_every_run_in_campaign_order(one_worker):
    rows = list(csv.DictReader(one_worker.open()))
    assert [(r["motor"], r["power"]) for r in rows] == [("1", "0.33"), ("1", "0.0"), ("4", "0.33"), ("4", "0.0"),
                                                        ("0", "1.0")]
    assert [int(r["index"]) for r in rows] == list(range(5))
    assert all(float(r["rmse_sum"]) > 0 and r["outcome"] in ("recovered", "yaw-spin", "survived") for r in rows)
    # (the same physics and flight software as sitl.run: test_a_row_replays_in_sitl_run_with_the_same_metrics)


def test_resume_after_a_partial_file_with_a_torn_last_line_equals_the_uninterrupted_run(one_worker, tmp_path):
    lines = one_worker.read_text().splitlines(keepends=True)
    part = tmp_path / "part.csv"
    part.write_text("".join(lines[:3]) + lines[3][:40])  # header, two runs, half a third
    assert campaign.main([*SMALL, "--serial", "--out", str(part), "--resume"]) == 0
    assert store.comparable(store.read_rows(part)) == store.comparable(store.read_rows(one_worker))
    assert [r["attempts"] for r in store.read_rows(part)] == [1] * 5


@pytest.mark.parametrize("mode", [["--serial"], ["--jobs", "1"]], ids=["serial", "local-cluster"])
def test_a_campaign_killed_with_sigkill_resumes_to_the_same_rows(one_worker, tmp_path, mode):
    """SIGKILL to the campaign's whole process group (with a LocalCluster: its scheduler, nanny and worker
    processes too) after two runs are on disk; ``--resume`` in the same mode runs only the rest."""
    out = tmp_path / "killed.csv"
    p = subprocess.Popen([sys.executable, "-m", "sitl.campaign", *SMALL, *mode, "--out", str(out)],
                         cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end and p.poll() is None:
            if out.exists() and len(out.read_text().splitlines()) >= 3:  # header and two runs on disk
                break
            time.sleep(0.05)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the campaign and any process it started
        p.wait(timeout=30)
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and _group_alive(p.pid):
        time.sleep(0.1)
    assert not _group_alive(p.pid), "a process of the killed campaign outlived the SIGKILL"
    n_before = len(store.read_rows(out))
    assert 2 <= n_before < 5
    assert campaign.main([*SMALL, *mode, "--out", str(out), "--resume", "--deadline", "300"]) == 0
    rows = store.read_rows(out)
    assert store.comparable(rows) == store.comparable(store.read_rows(one_worker))
    assert [r["attempts"] for r in rows] == [1] * 5


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


CONTROLLERS = '''
import os


class Raises:
    def __init__(self, ctx):
        raise RuntimeError("this controller cannot be built")

    def update(self, *a): ...
    def reset(self): ...
    def set_hold(self, hold): ...


class Dies(Raises):
    def __init__(self, ctx):
        os._exit(17)
'''


def test_a_run_that_raises_or_kills_its_worker_is_retried_once_then_recorded_and_the_campaign_goes_on(tmp_path):
    path = tmp_path / "bad_controllers.py"
    path.write_text(CONTROLLERS)
    out = tmp_path / "c.csv"
    ctls = f"{path}:Raises,{path}:Dies,ampc"
    assert campaign.main(["--controllers", ctls, "--duration", "1", "--jobs", "1", "--no-progress",
                          "--out", str(out), "--deadline", "300"]) == 0
    rows = store.read_rows(out)
    seen = [(r["outcome"], r["attempts"], r["error"]) for r in rows]
    assert [(r["outcome"], r["attempts"]) for r in rows[:2]] == [("failed", 2), ("failed", 2)], seen
    assert rows[2]["outcome"] != "failed", seen
    assert "RuntimeError: this controller cannot be built" in rows[0]["error"]
    assert "KilledWorker" in rows[1]["error"]
    # (a run the scheduler had just handed to the dying worker is retried like any other: 1 or 2 attempts)
    assert rows[2]["attempts"] in (1, 2) and rows[2]["error"] is None, seen


def test_two_workers_of_an_existing_loopback_cluster_give_the_rows_of_one_worker_bit_for_bit(one_worker, tmp_path):
    """A LocalCluster of 2 workers (the campaign's own kind, engine.connect) started apart from the campaign, which
    is a real command line given its address (--scheduler): the same rows as the default cluster of 1 worker."""
    client, cluster = engine.connect(engine.EngineConfig(workers=2))
    try:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        workers = client.scheduler_info()["workers"]
        assert len(workers) == 2 and all(a.startswith("tcp://127.0.0.1:") for a in workers)
        out = tmp_path / "existing.csv"
        p = _cli(*SMALL, "--scheduler", address, "--out", str(out), "--deadline", "300", timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
    finally:
        engine.close(client, cluster)
    assert store.comparable(store.read_rows(out)) == store.comparable(store.read_rows(one_worker))


def test_a_row_replays_in_sitl_run_with_the_same_metrics(tmp_path, capsys):
    """A mismatched plant, a second failure and a ramp: the report's replay command gives the row's numbers."""
    from evtol.airframe import load_airframe
    from sitl import run
    from sitl.campaigns.replay import write_replay
    from sitl.campaigns.spec import plant_airframe

    spec = RunSpec(motor=2, power=0.5, ramp_s=0.2, motor2=5, power2=0.8, at2_s=0.5, pitch_rate_deg_s=1.0,
                   mass_scale=1.05, thrust_scale=0.97, hub_scale=1.02, drag_scale=1.5, yaw_inertia_scale=0.9,
                   controller="mpc", duration_s=1.0)
    row = campaign.run_task(spec)
    af = load_airframe()
    cmd = write_replay(spec, af, plant_airframe(af, spec), tmp_path)
    assert load_airframe(str(tmp_path / f"run_{spec.run_id}_plant.toml")) == plant_airframe(af, spec)
    argv = cmd.split()[3:]  # after 'python -m sitl.run'
    assert run.main(argv) == 0
    m = store.flatten(json.loads(capsys.readouterr().out))
    keys = [k for k in store.METRIC_COLUMNS if k not in store.TIMING_COLUMNS and k in m]
    assert len(keys) > 40
    assert [m[k] for k in keys] == [row[k] for k in keys]


def test_bad_input_exits_2_with_one_line_naming_it_and_nothing_started(tmp_path, capsys):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[axes\nmotor = 1\n")
    out_of_range = tmp_path / "range.toml"
    out_of_range.write_text("[axes]\npower = [0.5, 1.5]\n")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[axes]\npowr = [0.5]\n")
    out = tmp_path / "never.csv"
    cases = [(["--motors", "7"], "--motors"), (["--powers", "1.5"], "--powers"), (["--powers", "0:1"], "--samples"),
             (["--controllers", "pid"], "pid"), (["--duration", "-1"], "duration"),
             (["--campaign", str(bad_toml)], "bad.toml"), (["--campaign", str(out_of_range)], "axes.power"),
             (["--campaign", str(unknown)], "powr"), (["--motors", "1", "--motors2", "9"], "--motors2")]
    for args, word in cases:
        try:
            code = run_cli(lambda a=args: campaign.main([*a, "--out", str(out)]))
        except SystemExit as exc:  # an argparse error
            code = exc.code
        assert code == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0] and "Traceback" not in err[0], (args, err)
        assert not out.exists()
    p = _cli("--motors", "7", "--out", str(out))  # the real command line, once
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--motors" in p.stderr
    assert not out.exists()


def test_grid_order_canonical_runs_and_seeded_samples():
    c = Campaign(axes={"motor": (0, 1, 2), "power": (0.0, 0.5), "motor2": (0, 2)}, duration_s=1.0)
    runs = c.runs()
    # healthy once (power and the second motor canonical), motor2 = motor left out, no duplicates
    assert [(r.motor, r.power, r.motor2) for r in runs] == [(0, 1.0, 0), (1, 0.0, 0), (1, 0.0, 2), (1, 0.5, 0),
                                                            (1, 0.5, 2), (2, 0.0, 0), (2, 0.5, 0)]
    assert len({r.run_id for r in runs}) == len(runs)
    s = Campaign(axes={"motor": (1, 2, 3), "power": Range(0.0, 1.0), "mass_scale": Range(0.9, 1.1)},
                 samples=20, seed=3, duration_s=1.0)
    a, b = s.runs(), s.runs()
    assert a == b and len(a) == 20 and all(0 <= r.power <= 1 and 0.9 <= r.mass_scale <= 1.1 for r in a)
    assert dataclasses.replace(s, seed=4).runs() != a
    assert parse_flag(AXIS["power"], "0:1:5") == (0.0, 0.25, 0.5, 0.75, 1.0)
    assert parse_flag(AXIS["motor"], "1-3,6") == (1, 2, 3, 6)
    with pytest.raises(SpecError, match="motor2"):
        RunSpec(motor=1, motor2=1)


def test_a_campaign_file_gives_the_same_runs_as_the_flags(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('duration_s = 2.0\nhealthy = true\n[axes]\nmotor = [1, 4]\npower = [0.33, 0.0]\n'
                 'controller = ["ampc", "mpc"]\nthrust_scale = { min = 0.9, max = 1.1, n = 3 }\n')
    from_file = Campaign(**load_campaign_file(f)).runs()
    args = campaign.build_parser().parse_args(["--motors", "1,4", "--powers", "0.33,0", "--controllers", "ampc,mpc",
                                               "--thrust-scale", "0.9:1.1:3", "--duration", "2", "--healthy"])
    assert campaign.campaign_from_args(args).runs() == from_file and len(from_file) == 30


def test_outcomes_separate_recovered_yaw_spin_survived_and_lost():
    t = np.arange(0, 12.001, 0.001)
    x = np.zeros((t.size, 18))
    om = outcome_metrics(t, x)
    assert classify(om, True) == "recovered"
    x[:, 5] = -np.radians(3.0)  # a steady 3 deg/s yaw rate, everything else still
    assert classify(outcome_metrics(t, x), False) == "yaw-spin"
    x[:, 3] = np.radians(1.0) * np.cos(t)  # pitch rate never settles, small
    assert classify(outcome_metrics(t, x), False) == "survived"
    x[:, 11] = np.linspace(0, -8.0, t.size)  # sinks 8 m (x12 is the altitude, up)
    assert classify(outcome_metrics(t, x), False) == "lost"


def test_progress_prints_plain_lines_with_an_eta_off_a_terminal():
    import io

    clock = iter(float(i) for i in range(100))
    s = io.StringIO()
    p = Progress(4, 0, stream=s, clock=lambda: next(clock))
    for _ in range(4):
        p.update("recovered")
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("campaign: 1/4 runs (25%) recovered 1") and "ETA 3s" in lines[0]
    assert lines[-1].startswith("campaign: 4/4 runs (100%)")
    assert format_duration(3725) == "1h02m"

    class Tty(io.StringIO):
        def isatty(self):
            return True

    clock = iter(float(i) for i in range(100))
    t = Tty()
    p = Progress(4, 2, stream=t, clock=lambda: next(clock))  # a resumed campaign: 2 runs already done
    p.update("lost")
    p.update("recovered")
    out = t.getvalue()
    assert out.startswith("\r[") and "3/4 runs (75%)" in out and out.endswith("4/4 runs (100%) lost 1 recovered 1, "
                                                                             "elapsed 2s, ETA 0s\n")


def test_the_report_writes_markdown_figures_and_replay_files(one_worker, tmp_path):
    out = tmp_path / "report"
    assert campaign.main(["report", str(one_worker), "--out", str(out), "--worst", "3"]) == 0
    md = (out / "report.md").read_text()
    for section in ("## Outcomes", "## Survival and recovery", "## Survivable envelope", "## The 3 worst cases"):
        assert section in md
    for fig in ("outcome_map.png", "altitude_loss.png", "peak_power_eq10.png", "envelope_survived.png"):
        assert (out / fig).stat().st_size > 1000
    assert md.count("python -m sitl.run --case ") == 3 and len(list((out / "cases").glob("*.toml"))) == 3


def test_docs_name_every_axis_flag_and_outcome():
    from sitl.campaigns.outcomes import OUTCOMES
    from sitl.campaigns.spec import AXES

    text = (REPO / "docs" / "campaigns.md").read_text()
    missing = [a.flag for a in AXES if f"`{a.flag}`" not in text or f"`{a.name}`" not in text]
    missing += [o for o in OUTCOMES if f"`{o}`" not in text]
    assert not missing, missing


def test_the_docs_report_is_the_grid_of_its_campaign_file_run_for_run():
    """docs/campaign/results.csv holds exactly the runs of docs/campaign/campaign.toml, in order: the run ids are
    stable (a change to RunSpec that renames runs shows here, and the docs report is then stale)."""
    runs = Campaign(**load_campaign_file(REPO / "docs" / "campaign" / "campaign.toml")).runs()
    rows = store.read_rows(REPO / "docs" / "campaign" / "results.csv")
    assert len(runs) == len(rows) >= 500
    assert [s.run_id for s in runs] == [r["run_id"] for r in rows]
