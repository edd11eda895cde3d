"""Calibration scan: scale Table 4's R and Q and compare case metrics with the paper's Table 5.

python bench/calibrate.py --r-scale 1 100 1000 --q-vz-scale 1 10 --cases case1 case3 --duration 10 --json
Prints one JSON object: a list of runs with their scales and metrics.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from dataclasses import replace  # noqa: E402

from autopilot.controller import ControllerConfig, HoverController  # noqa: E402
from autopilot.mpc import MpcConfig  # noqa: E402
from evtol.airframe import load_airframe  # noqa: E402
from evtol.lpv import build_all_families  # noqa: E402
from sitl.harness import metrics, run_closed_loop  # noqa: E402
from sitl.scenario import load_scenario  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--r-scale", type=float, nargs="+", default=[1.0])
    ap.add_argument("--q-vz-scale", type=float, nargs="+", default=[1.0])
    ap.add_argument("--q-pr-scale", type=float, nargs="+", default=[1.0], help="pitch and roll rate weights")
    ap.add_argument("--q-yaw-scale", type=float, nargs="+", default=[1.0])
    ap.add_argument("--cases", nargs="+", default=["case1", "case3"])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    af = load_airframe()
    fams = build_all_families(af)
    base = MpcConfig()
    runs = []
    for rs, qz, qr, qy in itertools.product(args.r_scale, args.q_vz_scale, args.q_pr_scale, args.q_yaw_scale):
        q = list(base.q_diag)
        q[2] *= qz
        q[3] *= qr
        q[4] *= qr
        q[5] *= qy
        mpc = replace(base, r_diag=tuple(r * rs for r in base.r_diag), q_diag=tuple(q))
        for case in args.cases:
            ctl = HoverController(af, ControllerConfig(mpc=mpc), fams)
            m = metrics(run_closed_loop(load_scenario(case), ctl, af, duration_s=args.duration))
            row = {"r_scale": rs, "q_vz_scale": qz, "q_pr_scale": qr, "q_yaw_scale": qy, **m}
            runs.append(row)
            if not args.json:
                r = m["rmse"]
                print(
                    f"R x{rs:<6g} Qvz x{qz:<6g} Qpr x{qr:<6g} Qyaw x{qy:<5g} {case}: "
                    f"peak {m['peak_motor_power_pct']:6.1f}% "
                    f"m{m['peak_power_motor']} vy_max {m['max_abs_vy_m_s']:.3f} vz_max {m['max_abs_vz_m_s']:.3f} "
                    f"alt_loss {m['altitude_loss_m']:.3f} rmse vy {r['vy_m_s']:.4f} vz {r['vz_m_s']:.4f} "
                    f"q {r['pitch_rate_deg_s']:.3f} r {r['yaw_rate_deg_s']:.3f} sum {r['sum']:.3f} "
                    f"settle {m['settle_time_s']} rec {m['recovered']}",
                    flush=True,
                )
    if args.json:
        print(json.dumps({"runs": runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
