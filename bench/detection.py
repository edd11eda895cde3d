"""Fault-detection benchmark: the detector as the closed loop's status source, paper preset controller.

python bench/detection.py [--json] [--matrix-duration S] [--healthy-duration S] [--no-noise-matrix] [--quick]
python bench/detection.py --timing [--json] [--timing-duration S] [--repeats N]

Prints (or, with --json, writes one JSON object to stdout):
- matrix: every motor 1..6 at 66%, 33% and 0% remaining power, failure at t = 0.5 s from steady healthy
  hover: detected motor, latency (failure -> detection) ms, estimated fraction at detection and at the end,
  false detections (any other motor, or before the failure), status changes; noise-free and with ESC noise;
- healthy: the paper's gusts (case1, case5, case6 with their failures removed) over 20 s, noise off and on:
  false detections and the largest residuals against the thresholds;
- case3: the paper's case 3 with the detector against the known failure: RMSE per channel and recovery;
- total_loss: motor 1 at 0% for 20 s, detector against known failure (what happens when yaw is given up);
- restore, ramp and second_failure: a restore (MAV_CMD_INJECT_FAILURE type OK), a failure ramped over 0.5 s
  and a second motor failing.
With --timing, only the detector's own cost: the telemetry of a healthy run (case1's gust, failures removed,
with ESC noise) and of a failed-motor run (case3: motor 1 at 33 %, latched, probe pulses) is recorded from the
closed loop, then replayed into fresh detectors; per ``update`` call: median, mean, 99th percentile, us.
The machine is shared: wall times are indicative only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time

import numpy as np

from autopilot.controller import HoverController
from autopilot.core import FlightCore
from autopilot.detector import EVENT_LOST, DetectorConfig, FaultDetector
from evtol.airframe import load_airframe
from evtol.frames import X_ROTOR
from evtol.messages import STEP_S
from sitl.esc import MotorFailure
from sitl.harness import make_plant, metrics, run_closed_loop
from sitl.run import build_controller
from sitl.scenario import Scenario, load_scenario

NOISE = {"esc_speed_noise_rad_s": 0.05, "esc_power_noise_W": 200.0, "seed": 1}
FAIL_AT_S = 0.5
POWERS = (0.66, 0.33, 0.0)
LATENCY_TARGET_MS = 50.0
ESTIMATE_TOL = 0.05
RMSE_KEYS = ("vx_m_s", "vy_m_s", "vz_m_s", "pitch_rate_deg_s", "roll_rate_deg_s", "yaw_rate_deg_s", "sum")


class Bench:
    def __init__(self) -> None:
        self.af = load_airframe()
        self.base = build_controller(self.af, "ampc", "paper")

    def controller(self) -> HoverController:
        """A fresh paper-preset controller (sitl.run.build_controller) sharing the read-only LPV families."""
        return HoverController(self.af, self.base.config, families=self.base.families)


def _events(det: FaultDetector) -> list[dict]:
    return [{"t_s": round(e.t_s, 6), "motor": e.motor, "kind": e.kind, "power_fraction": round(e.power_fraction, 4),
             "channel": e.channel, "text": e.text} for e in det.events]


def _error_pp(power: float, first, final: float | None) -> float | None:
    """Worst of the estimate at detection and the final one against the truth, percentage points."""
    if first is None or final is None:
        return None
    return round(100.0 * max(abs(first.power_fraction - power), abs(final - power)), 2)


def matrix_entry(b: Bench, motor: int, power: float, duration_s: float, plant_config: dict | None) -> dict:
    sc = Scenario(f"m{motor}_{power:.2f}", "", duration_s, (MotorFailure(motor, power, at_s=FAIL_AT_S),))
    det = FaultDetector(b.af)
    t0 = time.perf_counter()
    res = run_closed_loop(sc, b.controller(), b.af, status_source=det, plant_config=plant_config)
    wall = time.perf_counter() - t0
    m = metrics(res)
    lost = [e for e in det.events if e.kind == EVENT_LOST]
    right = [e for e in lost if e.motor == motor and e.t_s >= FAIL_AT_S]
    false = [e for e in lost if e not in right[:1]]
    first = right[0] if right else None
    final = det.estimates.get(motor)
    out = {
        "motor": motor, "power": power,
        "detected_motor": first.motor if first else None,
        "latency_ms": round(1e3 * (first.t_s - FAIL_AT_S), 3) if first else None,
        "estimate_at_detection": round(first.power_fraction, 4) if first else None,
        "estimate_final": round(final, 4) if final is not None else None,
        "error_pp": _error_pp(power, first, final),
        "channel": first.channel if first else None,
        "false_detections": len(false),
        "status_changes": det.counters.status_changes,
        "altitude_loss_m": round(m["altitude_loss_m"], 4),
        "max_tilt_deg": round(m["max_tilt_deg"], 3),
        "rmse_sum": round(m["rmse"]["sum"], 4),
        "wall_s": round(wall, 2),
    }
    out["ok"] = bool(first is not None and out["false_detections"] == 0 and out["error_pp"] is not None
                     and out["error_pp"] <= 100 * ESTIMATE_TOL
                     and (power > 0.34 or out["latency_ms"] <= LATENCY_TARGET_MS))
    return out


def healthy_entry(b: Bench, case: str, duration_s: float, plant_config: dict | None) -> dict:
    sc = dataclasses.replace(load_scenario(case), failures=())
    det = FaultDetector(b.af)
    res = run_closed_loop(sc, b.controller(), b.af, status_source=det, duration_s=duration_s,
                          plant_config=plant_config)
    m = metrics(res)
    c, cfg = det.counters, det.config
    return {
        "case": case, "pitch_rate_deg_s": sc.pitch_rate_deg_s, "roll_rate_deg_s": sc.roll_rate_deg_s,
        "noise": plant_config is not None, "sim_s": m["sim_s"],
        "false_detections": c.detections, "events": _events(det),
        "peak_motor_power_pct": round(m["peak_motor_power_pct"], 1),
        "max_power_deficit_x_Ph": round(c.max_power_deficit, 5), "power_tol_x_Ph": cfg.power_tol,
        "max_speed_deficit_rad_s2": round(c.max_speed_deficit_rad_s2, 3),
        "max_gated_speed_deficit_rad_s2": round(c.max_gated_speed_deficit_rad_s2, 3),
        "speed_tol_rad_s2": cfg.speed_tol_rad_s2,
    }


def _rmse(m: dict) -> dict:
    return {k: m["rmse"][k] for k in RMSE_KEYS}


def compare_known(b: Bench, sc: Scenario) -> dict:
    det = FaultDetector(b.af)
    m_det = metrics(run_closed_loop(sc, b.controller(), b.af, status_source=det))
    m_known = metrics(run_closed_loop(sc, b.controller(), b.af))
    rel = {k: (m_det["rmse"][k] - m_known["rmse"][k]) / m_known["rmse"][k] if m_known["rmse"][k] else 0.0
           for k in RMSE_KEYS}
    keys = ("recovered", "settle_time_s", "altitude_loss_m", "max_tilt_deg", "max_abs_yaw_deg",
            "peak_motor_power_pct", "final_altitude_error_m")
    return {
        "case": sc.name, "events": _events(det),
        "detector": {"rmse": _rmse(m_det), **{k: m_det[k] for k in keys}},
        "known": {"rmse": _rmse(m_known), **{k: m_known[k] for k in keys}},
        "rmse_rel_diff": {k: round(v, 5) for k, v in rel.items()},
    }


def scripted(b: Bench, failures, duration_s: float, restore: tuple[float, int] | None = None) -> dict:
    """A closed loop like sitl.harness.run_closed_loop (plant core -> FlightCore with the detector as its status
    source -> plant), plus a restore of a motor (plant.restore) mid-run."""
    sc = Scenario("scripted", "", duration_s, tuple(failures))
    pl = make_plant(sc, b.af)
    det = FaultDetector(b.af)
    core = FlightCore(b.af, b.controller(), det)
    K = int(round(duration_s / STEP_S))
    k_restore = None if restore is None else int(round(restore[0] / STEP_S))
    alt0 = pl.design_state()[11]
    alt_min = alt0
    for k in range(K + 1):
        if k == k_restore:
            pl.restore(restore[1])
        esc = pl.telemetry()
        x = pl.design_state()
        alt_min = min(alt_min, x[11])
        x_meas = x.copy()
        x_meas[X_ROTOR] = esc.rotor_speed_rad_s  # measured as the ESCs report them (as the harness does)
        out = core.step(k * STEP_S, x_meas, esc)
        if k < K:
            pl.step(out.u)
    x = pl.design_state()
    restored = [e for e in det.events if e.kind == "restored"]
    return {"failures": [dataclasses.asdict(f) for f in failures],
            "restore_latency_ms": (round(1e3 * (restored[0].t_s - restore[0]), 1)
                                   if restore is not None and restored else None),
            "restore": None if restore is None else {"t_s": restore[0], "motor": restore[1]},
            "events": _events(det), "final_status": {"motor": det.status.motor,
                                                     "power_fraction": round(det.status.power_fraction, 4)},
            "estimates": {str(k): round(v, 4) for k, v in det.estimates.items()},
            "altitude_loss_m": round(float(alt0 - alt_min), 4),
            "final_rotor_speeds_rad_s": [round(v, 2) for v in x[12:18]],
            "final_speed_m_s": round(float(np.linalg.norm(x[0:3])), 4)}


class _Recorder:
    """A status source (``autopilot.core.StatusSource``) that records what the detector is given (time,
    previous command, this step's ESC report) and passes it on."""

    def __init__(self, det: FaultDetector) -> None:
        self.det = det
        self.inputs: list = []

    @property
    def last_events(self) -> tuple:
        return self.det.last_events

    @property
    def estimate(self):
        return self.det.estimate

    def reset(self) -> None:
        self.det.reset()

    def update(self, t_s, u_cmd_prev, telemetry):
        self.inputs.append((t_s, np.array(u_cmd_prev, dtype=float), telemetry))
        return self.det.update(t_s, u_cmd_prev, telemetry)


def _replay_us(af, inputs: list, repeats: int) -> tuple[dict, list]:
    """Per-update wall time (us) of fresh detectors fed ``inputs``; the first call that runs the detector's step
    (the first report that pairs with a previous one: a compile would show there) is apart."""
    perf = time.perf_counter_ns
    samples: list[int] = []
    first_call_ms = None
    statuses = []
    for r in range(repeats):
        det = FaultDetector(af)
        out = []
        c = det.counters
        for t_s, u, tel in inputs:
            if r == 0 and first_call_ms is None:
                unpaired = c.unpaired + c.no_telemetry + c.bad_telemetry
                t0 = perf()
                s = det.update(t_s, u, tel)
                dt = perf() - t0
                if c.unpaired + c.no_telemetry + c.bad_telemetry == unpaired:  # paired: the step ran
                    first_call_ms = dt * 1e-6
                else:
                    samples.append(dt)
            else:
                t0 = perf()
                s = det.update(t_s, u, tel)
                samples.append(perf() - t0)
            out.append(s)
        statuses = out
    us = np.asarray(samples, dtype=float) * 1e-3
    return {"updates": len(inputs), "repeats": repeats, "median_us": round(float(np.median(us)), 2),
            "mean_us": round(float(np.mean(us)), 2), "p99_us": round(float(np.percentile(us, 99)), 2),
            "first_call_ms": round(first_call_ms, 3), "events": len(det.events)}, statuses


def timing(b: Bench, duration_s: float, repeats: int) -> dict:
    """The detector's cost per update over recorded healthy and failed-motor telemetry (see the docstring)."""
    runs = {"healthy": (dataclasses.replace(load_scenario("case1"), failures=()), NOISE),
            "failed": (load_scenario("case3"), None)}
    out: dict = {"benchmark": "detection_timing", "duration_s": duration_s}
    for name, (sc, pc) in runs.items():
        rec = _Recorder(FaultDetector(b.af))
        res = run_closed_loop(sc, b.controller(), b.af, status_source=rec, duration_s=duration_s, plant_config=pc)
        entry, statuses = _replay_us(b.af, rec.inputs, repeats)
        entry["case"] = sc.name
        entry["noise"] = pc is not None
        entry["replay_matches_closed_loop"] = list(statuses) == list(res.statuses)
        entry["latched_steps"] = sum(s.motor is not None for s in statuses)
        out[name] = entry
    return out


def _fmt_ms(v):
    return "-" if v is None else f"{v:.0f}"


def print_report(r: dict) -> None:
    print(f"fault detection bench ({r['wall_s']:.0f} s wall)")
    for name in ("matrix", "matrix_noise"):
        if name not in r:
            continue
        print(f"\n{name}: failure at t = {FAIL_AT_S} s, {r['matrix_duration_s']} s runs"
              + (" (ESC noise on)" if name == "matrix_noise" else ""))
        print("motor power  detected latency_ms est@det est_final err_pp false  alt_loss_m ok")
        for e in r[name]:
            print(f"{e['motor']:5d} {e['power']:5.2f}  {str(e['detected_motor']):8s} {_fmt_ms(e['latency_ms']):>10s}"
                  f" {e['estimate_at_detection']!s:>7s} {e['estimate_final']!s:>9s} {e['error_pp']!s:>6s}"
                  f" {e['false_detections']:5d} {e['altitude_loss_m']:10.4f}  {e['ok']}")
    print("\nhealthy gust runs:")
    for h in r["healthy"]:
        print(f"  {h['case']} noise={h['noise']}: false detections {h['false_detections']}, peak power "
              f"{h['peak_motor_power_pct']}%, max power deficit {h['max_power_deficit_x_Ph']} P_h "
              f"(tol {h['power_tol_x_Ph']}), max speed deficit {h['max_speed_deficit_rad_s2']} rad/s^2 "
              f"(tol {h['speed_tol_rad_s2']})")
    for key in ("case3", "total_loss"):
        if key not in r:
            continue
        c = r[key]
        print(f"\n{key} ({c['case']}): events {[e['text'] for e in c['events']]}")
        for who in ("detector", "known"):
            d = c[who]
            print(f"  {who:8s} RMSE sum {d['rmse']['sum']:.4f}  recovered {d['recovered']}  "
                  f"alt loss {d['altitude_loss_m']:.4f} m  max |yaw| {d['max_abs_yaw_deg']:.2f} deg")
        print(f"  relative RMSE difference {c['rmse_rel_diff']}")
    for key in ("restore", "ramp", "second_failure"):
        if key in r:
            ev = r[key]["events"]
            shown = ev if len(ev) <= 4 else ev[:2] + ev[-2:]
            print(f"\n{key}: {len(ev)} events {[(e['t_s'], e['text']) for e in shown]} -> {r[key]['final_status']}"
                  + (f", restore latency {r[key]['restore_latency_ms']} ms" if r[key]["restore_latency_ms"] else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--matrix-duration", type=float, default=3.0, help="seconds per matrix run (default 3)")
    ap.add_argument("--healthy-duration", type=float, default=20.0, help="seconds per healthy run (default 20)")
    ap.add_argument("--no-noise-matrix", action="store_true", help="skip the matrix with ESC noise on")
    ap.add_argument("--quick", action="store_true", help="matrix only (noise-free), no 20 s runs")
    ap.add_argument("--timing", action="store_true", help="only the detector's cost per update (replayed telemetry)")
    ap.add_argument("--timing-duration", type=float, default=20.0, help="seconds per timing recording (default 20)")
    ap.add_argument("--repeats", type=int, default=3, help="replays per timing recording (default 3)")
    args = ap.parse_args(argv)
    if not (0.6 < args.matrix_duration <= 60 and 0 < args.healthy_duration <= 60):
        ap.error("--matrix-duration must be in (0.6, 60] s and --healthy-duration in (0, 60] s")
    if not (0 < args.timing_duration <= 60 and 1 <= args.repeats <= 100):
        ap.error("--timing-duration must be in (0, 60] s and --repeats in [1, 100]")
    wall0 = time.perf_counter()
    b = Bench()
    if args.timing:
        r = timing(b, args.timing_duration, args.repeats)
        r["wall_s"] = round(time.perf_counter() - wall0, 1)
        ok = all(r[k]["replay_matches_closed_loop"] for k in ("healthy", "failed"))
        if args.json:
            print(json.dumps(r))
        else:
            for k in ("healthy", "failed"):
                e = r[k]
                print(f"{k:8s} ({e['case']}, {e['updates']} updates x {e['repeats']}): median {e['median_us']} us, "
                      f"mean {e['mean_us']} us, p99 {e['p99_us']} us, first call {e['first_call_ms']} ms, "
                      f"latched steps {e['latched_steps']}, replay = closed loop {e['replay_matches_closed_loop']}")
        return 0 if ok else 1
    r: dict = {"benchmark": "detection", "controller": "ampc, paper preset", "fail_at_s": FAIL_AT_S,
               "matrix_duration_s": args.matrix_duration, "noise": NOISE,
               "detector_config": dataclasses.asdict(DetectorConfig())}
    r["matrix"] = [matrix_entry(b, m, p, args.matrix_duration, None) for m in range(1, 7) for p in POWERS]
    if not (args.quick or args.no_noise_matrix):
        r["matrix_noise"] = [matrix_entry(b, m, p, args.matrix_duration, NOISE) for m in range(1, 7) for p in POWERS]
    r["healthy"] = []
    if not args.quick:
        for case in ("case1", "case5", "case6"):
            for pc in (None, NOISE):
                r["healthy"].append(healthy_entry(b, case, args.healthy_duration, pc))
        r["case3"] = compare_known(b, load_scenario("case3"))
        r["total_loss"] = compare_known(b, Scenario("total_loss_motor1", "", 20.0,
                                                    (MotorFailure(1, 0.0, at_s=FAIL_AT_S),)))
        r["restore"] = scripted(b, [MotorFailure(1, 0.33, at_s=FAIL_AT_S)], 5.0, restore=(2.0, 1))
        r["ramp"] = scripted(b, [MotorFailure(1, 0.33, at_s=FAIL_AT_S, ramp_s=0.5)], 3.0)
        r["second_failure"] = scripted(b, [MotorFailure(1, 0.66, at_s=FAIL_AT_S), MotorFailure(4, 0.33, at_s=1.5)],
                                       4.0)
    mats = r["matrix"] + r.get("matrix_noise", [])
    lat = [e["latency_ms"] for e in mats if e["latency_ms"] is not None and e["power"] < 0.5]
    r["summary"] = {
        "all_isolated": all(e["detected_motor"] == e["motor"] for e in mats),
        "max_latency_ms_at_33_and_below": max(lat) if lat else None,
        "max_latency_ms_at_66": max((e["latency_ms"] for e in mats if e["power"] > 0.5 and e["latency_ms"]),
                                    default=None),
        "max_error_pp": max((e["error_pp"] for e in mats if e["error_pp"] is not None), default=None),
        "false_detections_matrix": sum(e["false_detections"] for e in mats),
        "false_detections_healthy": sum(h["false_detections"] for h in r["healthy"]),
        "all_ok": all(e["ok"] for e in mats) and all(h["false_detections"] == 0 for h in r["healthy"]),
    }
    r["wall_s"] = round(time.perf_counter() - wall0, 1)
    if args.json:
        print(json.dumps(r, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else str(v)))
    else:
        print_report(r)
    return 0 if r["summary"]["all_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
