"""Figures like the paper's from a recorded flight (python -m gcs_tools plot FILE.tlog).

Uses evtol/plots.py (the same functions the paper reproduction uses) on the series of
gcs_tools/flightlog.py:

- ``velocities.png``: rigid-body velocities and rates, six panels (Figs. 6, 7, 9): body velocities from
  LOCAL_POSITION_NED rotated with ATTITUDE_QUATERNION, rates from ATTITUDE (``plots.plot_velocities``);
- ``rates.png``: pitch, roll and yaw rate (deg/s) with the MPC's eq. (15) references dashed (Fig. 9),
  from NAMED_VALUE_FLOAT REF_Q / REF_P / REF_R when the log has them;
- ``rotor_speeds.png``: rotor speeds from ESC_TELEMETRY rpm (Figs. 8, 10; ``plots.plot_rotor_speeds``);
- ``motor_power.png``: motor shaft power in % of hover power from NAMED_VALUE_FLOAT MOTn_PWR
  (``plots.plot_motor_power``);
- ``vertical.png``: vertical speed and acceleration (Fig. 5; ``plots.plot_vertical``);
- ``altitude.png``: height above home, with the detector's finding marked.

The time axis is simulated time (s). ``t_from``/``t_to`` select a window.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evtol import plots
from evtol.frames import X_DZ, X_PITCH_RATE, X_ROLL_RATE, X_VZ, X_YAW_RATE
from gcs_tools.flightlog import FlightLog

__all__ = ["plot_flight"]


def _sel(t: np.ndarray, t_from: float | None, t_to: float | None) -> np.ndarray:
    lo = -np.inf if t_from is None else t_from
    hi = np.inf if t_to is None else t_to
    return (t >= lo) & (t <= hi)


def _mark_events(ax, log: FlightLog, t0: float, t1: float) -> None:
    for e in log.events:
        if e.kind == "detected" and t0 <= e.t_s <= t1:
            ax.axvline(e.t_s, color="k", ls=":", lw=0.8)
            ax.annotate(e.text, (e.t_s, 0.98), xycoords=("data", "axes fraction"), fontsize=7, va="top")


def _rates(t: np.ndarray, x: np.ndarray, log: FlightLog, path: Path, title: str) -> Path:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    sel = (log.ref_t_s >= t[0]) & (log.ref_t_s <= t[-1]) if log.ref_t_s.size else np.zeros(0, bool)
    for ax, (label, idx) in zip(axes, [("pitch rate (deg/s)", X_PITCH_RATE), ("roll rate (deg/s)", X_ROLL_RATE),
                                       ("yaw rate (deg/s)", X_YAW_RATE)], strict=True):
        (line,) = ax.plot(t, np.degrees(x[:, idx]), lw=1.0, label="flight")
        if sel.any():  # Fig. 9's dashed lines: the MPC's eq. (15) rate references (REF_Q, REF_P, REF_R)
            ax.plot(log.ref_t_s[sel], np.degrees(log.refs[sel, idx - X_VZ]), lw=0.9, ls="--", color=line.get_color(),
                    label="MPC reference")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        _mark_events(ax, log, t[0], t[-1])
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8, title=None if sel.any() else "references not in the log", title_fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _altitude(t: np.ndarray, x: np.ndarray, log: FlightLog, path: Path, title: str) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t, x[:, X_DZ], lw=1.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("height above home (m)")
    ax.grid(alpha=0.3)
    _mark_events(ax, log, t[0], t[-1])
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_flight(log: FlightLog, out_dir: str | Path, hover_power_W: float, *, label: str = "flight",
                t_from: float | None = None, t_to: float | None = None) -> list[Path]:
    """Write the PNGs of the module docstring into ``out_dir`` (created); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sel = _sel(log.t_s, t_from, t_to)
    if sel.sum() < 2:
        raise ValueError(f"fewer than 2 samples in the window [{t_from}, {t_to}] s")
    t, x = log.t_s[sel], log.x[sel]
    paths = [
        plots.plot_velocities([(label, t, x)], out / "velocities.png", f"{label}: rigid-body velocities and rates"),
        _rates(t, x, log, out / "rates.png", f"{label}: angular rates"),
        plots.plot_vertical([(label, t, x)], out / "vertical.png", f"{label}: vertical speed and acceleration"),
        _altitude(t, x, log, out / "altitude.png", f"{label}: height above home"),
    ]
    esel = _sel(log.esc_t_s, t_from, t_to)
    if esel.sum() >= 2:
        paths.append(plots.plot_rotor_speeds([(label, log.esc_t_s[esel], log.rotor_speed_rad_s[esel])],
                                             out / "rotor_speeds.png", f"{label}: rotor speeds"))
    psel = _sel(log.power_t_s, t_from, t_to)
    if psel.sum() >= 2:
        pct = 100.0 * log.motor_power_W[psel] / hover_power_W
        paths.append(plots.plot_motor_power(log.power_t_s[psel], pct, out / "motor_power.png",
                                            f"{label}: motor power"))
    return paths
