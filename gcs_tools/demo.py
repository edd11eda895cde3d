"""python -m gcs_tools.demo [--out DIR] [--speed-factor F] — the whole flight stack end to end (make demo).

Starts the plant (on the ground, disarmed) and the autopilot, records the API link to a .tlog, then
as a ground station would: arm and take off to 10 m, hover, inject a motor-1 failure to 33% over
MAVLink (enabling SYS_FAILURE_EN first), wait for the detector's STATUSTEXT, hold, land, disarm.
Then it plots the recorded flight, computes the paper's metrics from the tlog and prints a summary.
Every step is one of the `python -m gcs_tools` commands a user would type; every process is stopped
at the end, and every wait is bounded (the demo ends by itself within a few minutes).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

PY = sys.executable


def _free_ports(n: int, kind: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


class Procs:
    def __init__(self, out: Path) -> None:
        self.out = out
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.out / f"{name}.log", "w")  # noqa: SIM115
        p = subprocess.Popen([PY, "-m", *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> None:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)

    def stop_all(self) -> None:
        for p in self.procs:
            self.stop(p, signal.SIGTERM)


def _tool(step: str, *args: str, timeout_s: float = 180.0) -> str:
    print(f"$ python -m gcs_tools {' '.join(args)}", flush=True)
    r = subprocess.run([PY, "-m", "gcs_tools", *args], capture_output=True, text=True, timeout=timeout_s)
    text = (r.stdout + r.stderr).strip()
    for line in text.splitlines():
        print(f"    {line}")
    if r.returncode != 0:
        raise SystemExit(f"demo: {step} failed (exit {r.returncode})")
    return r.stdout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m gcs_tools.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="where logs, the tlog and figures go")
    ap.add_argument("--speed-factor", default="1", help="plant pacing (sim time / wall time, default 1)")
    ap.add_argument("--alt", type=float, default=10.0, help="hover altitude, m")
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    hil, can_port = _free_ports(2, socket.SOCK_STREAM)
    gcs, gcs_bind, api, api_bind = _free_ports(4, socket.SOCK_DGRAM)
    tlog = out / "flight.tlog"
    procs = Procs(out)
    t_wall0 = time.monotonic()
    try:
        procs.start("plant", "sitl.plant", "--hil-port", str(hil), "--can-port", str(can_port),
                    "--speed-factor", args.speed_factor, "--duration", "240", "--connect-timeout", "60",
                    "--metrics-json", str(out / "plant.json"))
        procs.start("autopilot", "autopilot", "--hil-port", str(hil), "--can-port", str(can_port),
                    "--gcs-port", str(gcs), "--gcs-bind-port", str(gcs_bind), "--api-port", str(api),
                    "--api-bind-port", str(api_bind), "--reconnect-timeout", "5")
        print(f"plant and autopilot started (HIL {hil}, CAN {can_port}; ground station on UDP {gcs}, "
              f"recorder on the API link {api})", flush=True)
        rec = procs.start("recorder", "gcs_tools", "record", "--port", str(api), "--out", str(tlog),
                          "--csv", str(out / "flight.csv"), "--duration", "230")
        g = ("--port", str(gcs))
        _tool("hover", "hover", "--alt", str(args.alt), *g, "--timeout", "120")
        time.sleep(3.0)
        _tool("inject", "inject", "--motor", "1", "--power", "0.33", "--enable", "--wait-detect", *g,
              "--timeout", "30")
        time.sleep(10.0)
        _tool("land", "land", *g, "--timeout", "150")
        time.sleep(1.0)
        procs.stop(rec, signal.SIGINT)
    finally:
        procs.stop_all()
    _tool("plot", "plot", str(tlog), "--out", str(out))
    whole = json.loads(_tool("report", "report", str(tlog), "--json"))
    t_fail = whole.get("detected_at_s")
    rep = whole
    if t_fail is not None:  # the paper's metrics over the failure and the hold after it (before landing)
        rep = json.loads(_tool("report", "report", str(tlog), "--json", "--from", f"{t_fail:.3f}",
                               "--to", f"{t_fail + 8.0:.3f}"))
    (out / "report.json").write_text(json.dumps(rep, indent=1) + "\n")
    print("\nsummary")
    print(f"  flight recorded: {tlog} ({tlog.stat().st_size // 1024} KiB, "
          f"{whole.get('tlog', {}).get('sequence_gaps', '?')} sequence gaps); figures and logs in {out}/")
    print(f"  failure detected at t = {t_fail} s: {whole.get('failure_texts')}")
    r = rep.get("rmse", {})
    print("  from the failure on (8 s): RMSE " + ", ".join(f"{k} {v:.4f}" for k, v in r.items()))
    for key in ("peak_motor_power_pct", "peak_power_motor", "max_abs_vz_m_s", "altitude_loss_m"):
        if key in rep:
            print(f"  {key}: {rep[key]}")
    print(f"  wall time {time.monotonic() - t_wall0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
