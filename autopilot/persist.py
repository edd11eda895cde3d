"""What an autopilot restarted in flight keeps from before: the home (the altitude reference).

A flight computer can reset in the air (a watchdog, a crash, a SIGKILL in SITL). The new process
air-starts in hover hold where it finds the vehicle; without the old home it would report altitudes
against a different reference (11.46 m for a vehicle 10.00 m above its home: the CG's height on the
gear). ArduPilot keeps the home in persistent memory across such a reset for the same reason
(``AP_HAL::Util::PersistentData``, restored after a watchdog reset in flight); this is ours.

``HomeRecord``: the home (east, north, up in the plant's local frame, m; yaw, rad), the simulated
time it was last written at, s, and the wall clock then (Unix s). The shell (``autopilot.app``)
writes it atomically (a temporary file and ``os.replace``, mode 0600, in a directory only the user
can write) whenever the home changes and every ``REFRESH_S`` of simulated time while it is set.

A restarted autopilot uses the record only if it describes this simulation: written at most
``MAX_GAP_S`` of simulated time before the first state it sees and not later than it (a new
simulation starts again near t = 0 and so rejects an older run's record), and at most ``MAX_GAP_S``
of wall time ago. Anything else (no file, a malformed one, a foreign owner) means no home, as before.
"""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from autopilot.control import HoldPoint
from evtol.runtime import runtime_dir

#: The record is rewritten at least this often while a home is set, s of simulated time.
REFRESH_S = 0.5
#: A record older than this (simulated or wall time) is not this flight's, s.
MAX_GAP_S = 30.0
_FORMAT = 1


@dataclass(frozen=True)
class HomeRecord:
    """The home as last recorded; every number finite."""

    home: HoldPoint
    sim_t_s: float
    wall_unix_s: float

    def __post_init__(self) -> None:
        h = self.home
        values = (h.east_m, h.north_m, h.up_m, h.yaw_rad, self.sim_t_s, self.wall_unix_s)
        if not all(isinstance(v, float) and math.isfinite(v) for v in values):
            raise ValueError(f"HomeRecord: every field must be a finite float, got {self!r}")
        if self.sim_t_s < 0:
            raise ValueError(f"HomeRecord.sim_t_s must be >= 0, got {self.sim_t_s}")

    def applies(self, sim_t_s: float, wall_unix_s: float, max_gap_s: float = MAX_GAP_S) -> bool:
        """True if the record is this simulation's, seen at (sim_t_s, wall_unix_s) (module docstring)."""
        d_sim = sim_t_s - self.sim_t_s
        d_wall = wall_unix_s - self.wall_unix_s
        return 0.0 <= d_sim <= max_gap_s and -1.0 <= d_wall <= max_gap_s


def default_path(hil_port: int) -> Path:
    """The record of the autopilot on HIL port ``hil_port``: $XDG_RUNTIME_DIR/evtol-sitl/ (a per-user
    directory by definition) or, without it, <tmp>/evtol-sitl-<uid>/."""
    return runtime_dir() / f"autopilot-{int(hil_port)}-home.json"


def _private_dir(d: Path) -> None:
    """Create d (mode 0700) or check that the existing one is ours and not writable by others."""
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = d.stat()
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise PermissionError(f"{d} is not a private directory of this user")


def write(path: Path, rec: HomeRecord) -> None:
    """Write the record atomically (readers see the old or the new one, never a part). Raises OSError."""
    _private_dir(path.parent)
    h = rec.home
    body = json.dumps({"format": _FORMAT, "home": [h.east_m, h.north_m, h.up_m, h.yaw_rad],
                       "sim_t_s": rec.sim_t_s, "wall_unix_s": rec.wall_unix_s})
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(body)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def read(path: Path) -> HomeRecord | None:
    """The record at path, or None if there is none or it is not a valid record of ours."""
    try:
        st = path.stat()
        if st.st_uid != os.getuid():
            return None
        data = json.loads(path.read_text())
        if data.get("format") != _FORMAT:
            return None
        e, n, u, yaw = (float(v) for v in data["home"])
        return HomeRecord(HoldPoint(e, n, u, yaw), float(data["sim_t_s"]), float(data["wall_unix_s"]))
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
