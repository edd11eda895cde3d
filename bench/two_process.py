"""Two-process benchmark: the real plant and autopilot processes over the HIL link and the CAN bus, against
the same flight in one process.

python bench/two_process.py [--json] [--duration 20] [--free-run 60] [--busy-poll-us default,0]
                            [--breakdown 8] [--repeat 1]

1. In process: ``sitl.run.run_case("case3", detector=True)`` (the same plant core, the same flight core with
   the same fault detector, no links) for --duration s: its real-time factor.
2. Lockstep, --speed-factor max, case 3 for --duration s: real-time factor of the pair, once per
   --busy-poll-us value (0 = always block; see --help), and the headline **ratio two-process / in-process**
   of each (the in-process factor of the same round). --repeat N repeats 1-2 N times, alternating.
3. Per-step breakdown (--breakdown S, 0 = skip): one more lockstep run of S s with timing wrappers around each
   process's pieces (bench/step_profile.py: decode, detector, commander, controller, GCS endpoint, encode,
   send, waiting), in CPU and wall microseconds per step. The wrappers cost ~2 us per call.
4. CPU per simulated step of each process (--cpu S, 0 = skip): lockstep at --speed-factor max with busy polling
   off (so a process's CPU is its work, its system calls and its wake-ups, not spinning), run for 2 s and for
   2 + S s; each process's CPU (user + system, from its rusage when it exits) of the longer run minus the
   shorter one's, over the S * 1000 steps between: start-up (imports, trim, LPV families) cancels. Far less
   noisy on a shared machine than the wall-clock ratio; --repeat rounds alternate.
5. --no-lockstep at 1 kHz of wall clock (speed factor 1), case 3 for --free-run s, with the first
   --busy-poll-us value: missed step deadlines (the six commands of a step not in before the next
   tick) and the step-start jitter.
Ports are picked free on 127.0.0.1; both processes are stopped at the end.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_profile import print_table, profile  # noqa: E402

from tests.procs import stack, wait  # noqa: E402


def in_process(duration_s: float) -> dict:
    """The same case in one process (run_case with the fault detector): real-time factor of its loop."""
    from sitl.run import run_case

    _, m = run_case("case3", detector=True, duration_s=duration_s)
    return {"sim_s": m["sim_s"], "wall_s": m["wall_s"], "realtime_factor": m["realtime_factor"],
            "recovered": m["recovered"], "rmse_sum": m["rmse"]["sum"]}


def run(mode_args: list[str], duration: float, timeout: float, busy_poll: str) -> dict:
    """busy_poll: "" (each process's default), "US" (both), or "PLANT_US:AUTOPILOT_US"."""
    with tempfile.TemporaryDirectory() as d:
        mp = Path(d) / "m.json"
        parts = busy_poll.split(":") if busy_poll else []
        bp_plant = ["--busy-poll-us", parts[0]] if parts else []
        bp_ap = ["--busy-poll-us", parts[-1]] if parts else []
        with stack() as st:
            plant = st.plant("--case", "case3", "--duration", str(duration), "--metrics-json", str(mp), "--quiet",
                             *bp_plant, *mode_args)
            st.autopilot("--reconnect-timeout", "2", "--quiet", *bp_ap)
            wait(plant, timeout)
        m = json.loads(mp.read_text())
    return {"link": m["link"], "recovered": m["recovered"], "rmse_sum": m["rmse"]["sum"]}


def _reap(p, timeout_s: float) -> float:
    """Wait (bounded) for child ``p`` to exit; its CPU seconds (user + system) from the kernel's rusage."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        pid, _status, ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            p.returncode = 0  # reaped here: Popen must not wait for it again
            return ru.ru_utime + ru.ru_stime
        time.sleep(0.01)
    raise RuntimeError(f"{p.args} did not finish within {timeout_s} s")


def _cpu_run(duration: float) -> tuple[float, float, dict]:
    """(plant CPU s, autopilot CPU s, plant link summary) of one lockstep run, busy polling off."""
    with tempfile.TemporaryDirectory() as d:
        mp = Path(d) / "m.json"
        with stack() as st:
            plant = st.plant("--case", "case3", "--duration", str(duration), "--metrics-json", str(mp), "--quiet",
                             "--speed-factor", "max", "--busy-poll-us", "0")
            ap = st.autopilot("--reconnect-timeout", "0.2", "--quiet", "--busy-poll-us", "0")
            cpu_plant = _reap(plant, 30 * duration + 60)
            cpu_ap = _reap(ap, 60)
        return cpu_plant, cpu_ap, json.loads(mp.read_text())["link"]


def cpu_per_step(seconds: float, short_s: float = 2.0) -> dict:
    """Steady CPU microseconds per simulated step of each process (start-up subtracted, see the docstring)."""
    a_pl, a_ap, _ = _cpu_run(short_s)
    b_pl, b_ap, link = _cpu_run(short_s + seconds)
    steps = round(seconds / 1e-3)
    plant_us, ap_us = 1e6 * (b_pl - a_pl) / steps, 1e6 * (b_ap - a_ap) / steps
    return {"steps": steps, "plant_cpu_us_per_step": plant_us, "autopilot_cpu_us_per_step": ap_us,
            "sum_cpu_us_per_step": plant_us + ap_us, "realtime_factor": link["realtime_factor"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--free-run", type=float, default=60.0)
    ap.add_argument("--busy-poll-us", default="default,0",
                    help="comma-separated budgets for the lockstep runs: 'default' (each process's own), US (both), "
                    "or PLANT_US:AUTOPILOT_US; the first is the headline and the free run's")
    ap.add_argument("--breakdown", type=float, default=8.0, help="seconds of the wrapped run (0: none)")
    ap.add_argument("--cpu", type=float, default=0.0,
                    help="seconds of steady lockstep whose CPU per step is measured (0: none)")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of in-process + lockstep (+ --cpu) runs")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    budgets = ["" if b == "default" else b for b in args.busy_poll_us.split(",")]
    in_process(0.3)  # numba and PIQP warm, the LPV families cached: not timed
    rounds = []
    for _ in range(max(1, args.repeat)):
        rnd = {"in_process": in_process(args.duration)}
        for b in budgets:
            ls = run(["--speed-factor", "max"], args.duration, 30 * args.duration + 60, b)
            rnd[f"lockstep_busy_poll_{b or 'default'}"] = {
                "busy_poll": b or "default", "plant_busy_poll": ls["link"].get("busy_poll"),
                "sim_s": ls["link"]["sim_s"], "wall_s": ls["link"]["wall_s"],
                "realtime_factor": ls["link"]["realtime_factor"],
                "ratio_to_in_process": ls["link"]["realtime_factor"] / rnd["in_process"]["realtime_factor"],
                "recovered": ls["recovered"], "rmse_sum": ls["rmse_sum"]}
        if args.cpu > 0:
            rnd["cpu"] = cpu_per_step(args.cpu)
        rounds.append(rnd)
    out: dict = {"rounds": rounds, "ratio_to_in_process": {
        f"busy_poll_{b or 'default'}": [r[f"lockstep_busy_poll_{b or 'default'}"]["ratio_to_in_process"]
                                        for r in rounds] for b in budgets}}
    out["lockstep"] = rounds[0][f"lockstep_busy_poll_{budgets[0] or 'default'}"]  # the headline variant
    out["in_process"] = rounds[0]["in_process"]
    if args.cpu > 0:
        out["cpu_us_per_step"] = {k: [r["cpu"][k] for r in rounds] for k in
                                  ("plant_cpu_us_per_step", "autopilot_cpu_us_per_step", "sum_cpu_us_per_step")}
    if args.breakdown > 0:
        b0 = budgets[0]
        out["breakdown"] = profile(args.breakdown, int(b0.split(":")[-1]) if b0 else None)
    if args.free_run > 0:
        fr = run(["--no-lockstep", "--speed-factor", "1"], args.free_run, args.free_run + 120, budgets[0])
        link = fr["link"]
        out["free_run"] = {"sim_s": link["sim_s"], "steps": link["steps"], "deadline_misses": link["deadline_misses"],
                           "miss_fraction": link["deadline_misses"] / max(1, link["steps"]),
                           "commands_late": link["commands_late"], "jitter_us": link.get("jitter_us"),
                           "response_us": link.get("response_us"), "gc": link.get("gc"),
                           "recovered": fr["recovered"]}
    if args.json:
        print(json.dumps(out))
        return 0
    for i, r in enumerate(rounds):
        ip = r["in_process"]
        print(f"round {i + 1}: in process {ip['realtime_factor']:.2f}x real time")
        for b in budgets:
            ls = r[f"lockstep_busy_poll_{b or 'default'}"]
            print(f"  two processes, busy poll {b or 'default'}: {ls['realtime_factor']:.2f}x real time, "
                  f"ratio {ls['ratio_to_in_process']:.3f} (recovered {ls['recovered']}, rmse sum {ls['rmse_sum']:.5f})")
        if "cpu" in r:
            c = r["cpu"]
            print(f"  CPU per step (blocking, {c['steps']} steps): plant {c['plant_cpu_us_per_step']:.0f} us, "
                  f"autopilot {c['autopilot_cpu_us_per_step']:.0f} us, sum {c['sum_cpu_us_per_step']:.0f} us")
    if "breakdown" in out:
        print(f"\nbreakdown (wrapped run, {out['breakdown']['realtime_factor']:.2f}x real time):")
        print_table(out["breakdown"])
    if "free_run" in out:
        print("\nfree run:", json.dumps(out["free_run"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
