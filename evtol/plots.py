"""Figures like the paper's (Figs. 5-10) from plain time series. matplotlib, Agg backend (no screen).

Every function takes arrays in SI units (Table 3 order) and writes one PNG; labels carry units.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from evtol.airframe import MOTOR_NAMES  # noqa: E402
from evtol.frames import X_PITCH_RATE, X_ROLL_RATE, X_VX, X_VY, X_VZ, X_YAW_RATE  # noqa: E402
from evtol.messages import N_ROTORS  # noqa: E402

MOTOR_TAGS = ("FR", "FL", "MR", "ML", "RR", "RL")


def _finish(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_velocities(runs: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """Rigid-body velocities (Figs. 6, 7, 9): runs of (label, t_s (K,), x (K, 18))."""
    fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    names = [("V_x lateral (m/s)", X_VX, 1.0), ("pitch rate (deg/s)", X_PITCH_RATE, np.degrees(1.0)),
             ("V_y longitudinal (m/s)", X_VY, 1.0), ("roll rate (deg/s)", X_ROLL_RATE, np.degrees(1.0)),
             ("V_z vertical (m/s)", X_VZ, 1.0), ("yaw rate (deg/s)", X_YAW_RATE, np.degrees(1.0))]
    for ax, (label, idx, scale) in zip(axes.ravel(), names, strict=True):
        for run_label, t, x in runs:
            ax.plot(t, x[:, idx] * scale, label=run_label, lw=1.0)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_rates_with_refs(
    runs: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]], path: Path, title: str = ""
) -> Path:
    """Angular rates with their references (Fig. 9 right): runs of (label, t, x (K, 18), ref (K, 4))."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for ax, (label, idx) in zip(axes, [("pitch rate (deg/s)", X_PITCH_RATE), ("roll rate (deg/s)", X_ROLL_RATE),
                                       ("yaw rate (deg/s)", X_YAW_RATE)], strict=True):
        for run_label, t, x, ref in runs:
            (line,) = ax.plot(t, np.degrees(x[:, idx]), lw=1.0, label=run_label)
            ax.plot(t, np.degrees(ref[:, idx - X_VZ]), lw=0.9, ls="--", color=line.get_color(),
                    label=f"{run_label} reference")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)


def plot_rotor_speeds(runs: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """Propeller speeds (Figs. 8, 10): runs of (label, t, n (K, 6)); solid first run, dotted others."""
    fig, ax = plt.subplots(figsize=(9, 5))
    styles = ["-", ":", "--", "-."]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for r, (run_label, t, n) in enumerate(runs):
        for i in range(N_ROTORS):
            ax.plot(t, n[:, i], ls=styles[r % len(styles)], color=colors[i], lw=1.0,
                    label=f"{MOTOR_TAGS[i]} {run_label}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("propeller speed (rad/s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=len(runs))
    if title:
        ax.set_title(title)
    return _finish(fig, path)


def plot_motor_power(t: np.ndarray, power_pct: np.ndarray, path: Path, title: str = "") -> Path:
    """Motor shaft power in % of hover power, (K, 6)."""
    fig, ax = plt.subplots(figsize=(9, 4))
    for i in range(N_ROTORS):
        ax.plot(t, power_pct[:, i], lw=1.0, label=f"{i + 1} {MOTOR_NAMES[i]}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("motor power (% of hover)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    if title:
        ax.set_title(title)
    return _finish(fig, path)


def plot_vertical(runs: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """Vertical speed and acceleration (Fig. 5): runs of (label, t, x (K, 18))."""
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for run_label, t, x in runs:
        vz = x[:, X_VZ]
        axes[0].plot(t, vz, lw=1.0, label=run_label)
        axes[1].plot(t, np.gradient(vz, t), lw=1.0, label=run_label)
    axes[0].set_ylabel("V_z (m/s)")
    axes[1].set_ylabel("dV_z/dt (m/s^2)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return _finish(fig, path)
