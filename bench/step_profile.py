"""Where a lockstep step goes: CPU time per step of the main pieces of each process.

python bench/step_profile.py [--json] [--duration 8] [--busy-poll-us 0]

Runs the real plant and autopilot (case 3, lockstep, --speed-factor max), each with timing wrappers
around its main functions (CPU time of the calling thread, time.thread_time, and wall time), and
reports per simulated step: the piece's CPU time (kernel time of its syscalls included) and its wall
time. Nested pieces are included in their parents. The autopilot's step is ``Autopilot._control`` calling
``FlightCore.step`` (fault detector -> commander -> eq. 14 limits -> controller); the plant publishes the
ESC statuses and ODOMETRY each step (HIL_SENSOR only to a client that asks for it, which ours does not).
The wrappers cost ~2 us per call, so the absolute numbers are a little high; the default --busy-poll-us 0
keeps polling out of the waits.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.procs import stack, wait  # noqa: E402

# Run inside each process (python -c): wrap, run the module's main, dump the table at exit.
_WRAPPER = r"""
import atexit, collections, json, sys, time
acc = collections.defaultdict(lambda: [0, 0.0, 0.0])
order = []
def wrap(obj, name, key):
    f = getattr(obj, name)
    order.append(key)
    def g(*a, **k):
        c0 = time.thread_time(); t0 = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            e = acc[key]; e[0] += 1; e[1] += time.thread_time() - c0; e[2] += time.perf_counter() - t0
    setattr(obj, name, g)
role, out_path = sys.argv[1], sys.argv[2]
if role == "autopilot":
    from autopilot import app, commander, controller, core, detector, scheduler
    from evtol.wire import can_tcp, hil
    wrap(app.Autopilot, "run", "loop (all of it)")
    wrap(app.Autopilot, "_control", "control step (flight core + send)")
    wrap(core.FlightCore, "step", "  flight core step")
    wrap(detector.FaultDetector, "update", "    fault detector")
    wrap(commander.Commander, "update", "    commander")
    wrap(scheduler.InputLimits, "u_max", "    input limits (eq. 14)")
    wrap(controller.HoverController, "update", "    controller")
    wrap(app.Autopilot, "_send", "  ESC commands: encode + send")
    wrap(app.MotorBusCodec, "pack_step", "    CAN encode (the six commands at once)")
    wrap(app.Autopilot, "_ingest", "receive: HIL + CAN, parse")
    wrap(hil.MavStream, "poll", "  HIL recv + pymavlink parse")
    wrap(can_tcp.TcpCanBus, "recv_batch", "  CAN recv + records")
    wrap(app.MotorBusCodec, "decode", "  CAN decode (per frame)")
    wrap(app.hil, "plant_state_from_odometry", "decode the ODOMETRY (in the control step)")
    wrap(app.Autopilot, "_wait", "wait for the plant")
    wrap(app.Autopilot, "_poll_gcs", "ground-station endpoint")
    steps_key = "control step (flight core + send)"
    from autopilot.__main__ import main
else:
    import sitl.plant as sp
    from evtol.wire import can_tcp, hil
    wrap(sp.PlantProcess, "run", "loop (all of it)")
    wrap(sp.PlantProcess, "publish", "publish: ESC status + ODOMETRY")
    wrap(sp.NonlinearPlant, "telemetry", "  ESC report (plant core)")
    wrap(hil, "odometry_message", "  ODOMETRY build")
    wrap(sp.hil.MavStream, "send", "  HIL pack + send")
    wrap(sp.MotorBusCodec, "pack_step", "  CAN encode (the step's statuses at once)")
    wrap(can_tcp.TcpCanHub, "send_local_records", "  CAN send (hub)")
    wrap(sp.PlantProcess, "collect", "collect the commands (incl. wait)")
    wrap(can_tcp.HubLocalBus, "recv_batch", "  CAN recv (hub, incl. wait)")
    wrap(sp.PlantProcess, "_sort_commands", "  decode + count commands")
    wrap(sp.NonlinearPlant, "step", "physics step (compiled)")
    wrap(sp.PlantProcess, "record", "recording")
    steps_key = "publish: ESC status + ODOMETRY"
    main = sp.main
def dump():
    n = max(1, acc[steps_key][0])
    rows = {k: {"calls": acc[k][0], "cpu_us_per_step": 1e6 * acc[k][1] / n, "wall_us_per_step": 1e6 * acc[k][2] / n}
            for k in order if k in acc}
    with open(out_path, "w") as fh:
        json.dump({"steps": n, "pieces": rows}, fh)
atexit.register(dump)
from evtol.cli import run_cli
sys.argv = [role] + sys.argv[3:]
try:
    run_cli(main)
except SystemExit:
    pass
"""


def profile(duration_s: float, busy_poll_us: int | None) -> dict:
    """One wrapped lockstep run of case 3: {"realtime_factor", "busy_poll_us", "plant", "autopilot"}, each
    process's {"steps", "pieces": {name: {"calls", "cpu_us_per_step", "wall_us_per_step"}}}."""
    bp = [] if busy_poll_us is None else ["--busy-poll-us", str(busy_poll_us)]  # None: each process's default
    with tempfile.TemporaryDirectory() as d:
        out_p, out_a, mp = Path(d) / "plant.json", Path(d) / "ap.json", Path(d) / "m.json"
        with stack() as st:
            plant = st.spawn([sys.executable, "-c", _WRAPPER, "plant", str(out_p), "--case", "case3", "--duration",
                              str(duration_s), "--speed-factor", "max", "--quiet", "--metrics-json", str(mp),
                              "--hil-port", str(st.hil_port), "--can-port", str(st.can_port), *bp])
            autopilot = st.spawn([sys.executable, "-c", _WRAPPER, "autopilot", str(out_a), "--quiet",
                                  "--reconnect-timeout", "1", "--hil-port", str(st.hil_port), "--can-port",
                                  str(st.can_port), "--gcs-port", str(st.gcs_port),
                                  "--gcs-bind-port", str(st.gcs_bind_port), "--api-port", str(st.api_port),
                                  "--api-bind-port", str(st.api_bind_port), *bp])
            wait(plant, 60 * duration_s + 60)
            wait(autopilot, 60)
        link = json.loads(mp.read_text())["link"]
        return {"realtime_factor": link["realtime_factor"], "busy_poll_us": busy_poll_us,
                "plant": json.loads(out_p.read_text()), "autopilot": json.loads(out_a.read_text())}


def print_table(out: dict) -> None:
    for role in ("plant", "autopilot"):
        print(f"\n{role} (per step: CPU us / wall us)")
        for k, r in out[role]["pieces"].items():
            print(f"  {k:40s} {r['cpu_us_per_step']:7.1f} {r['wall_us_per_step']:8.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--busy-poll-us", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = profile(args.duration, args.busy_poll_us)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"lockstep case 3, {args.duration:g} s, busy poll {args.busy_poll_us} us: "
          f"{out['realtime_factor']:.2f}x real time")
    print_table(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
