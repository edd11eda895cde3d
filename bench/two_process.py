"""Two-process benchmark: the real plant and autopilot processes over the HIL link and the CAN bus.

python bench/two_process.py [--json] [--duration 20] [--free-run 60] [--busy-poll-us default,0]

1. Lockstep, --speed-factor max, case 3 for --duration s: real-time factor of the pair, once per
   --busy-poll-us value (the first is the headline; 0 = always block; see --help).
2. --no-lockstep at 1 kHz of wall clock (speed factor 1), case 3 for --free-run s, with the first
   --busy-poll-us value: missed step deadlines (the six commands of a step not in before the next
   tick) and the step-start jitter.
Ports are picked free on 127.0.0.1; both processes are stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.procs import stack, wait  # noqa: E402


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--free-run", type=float, default=60.0)
    ap.add_argument("--busy-poll-us", default="default,0",
                    help="comma-separated budgets for the lockstep runs: 'default' (each process's own), US (both), "
                    "or PLANT_US:AUTOPILOT_US; the first is the headline and the free run's")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    budgets = ["" if b == "default" else b for b in args.busy_poll_us.split(",")]
    out = {}
    for i, b in enumerate(budgets):
        ls = run(["--speed-factor", "max"], args.duration, 30 * args.duration + 60, b)
        res = {"busy_poll": b or "default", "plant_busy_poll": ls["link"].get("busy_poll"),
               "sim_s": ls["link"]["sim_s"], "wall_s": ls["link"]["wall_s"],
               "realtime_factor": ls["link"]["realtime_factor"], "recovered": ls["recovered"],
               "rmse_sum": ls["rmse_sum"]}
        out["lockstep" if i == 0 else f"lockstep_busy_poll_{b or 'default'}"] = res
    if args.free_run > 0:
        fr = run(["--no-lockstep", "--speed-factor", "1"], args.free_run, args.free_run + 120, budgets[0])
        link = fr["link"]
        out["free_run"] = {"sim_s": link["sim_s"], "steps": link["steps"], "deadline_misses": link["deadline_misses"],
                           "miss_fraction": link["deadline_misses"] / max(1, link["steps"]),
                           "commands_late": link["commands_late"], "jitter_us": link.get("jitter_us"),
                           "recovered": fr["recovered"]}
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
