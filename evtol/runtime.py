"""Where the stack keeps its per-user runtime files (the CAN commander token, the autopilot's home record).

``runtime_dir()``: ``$XDG_RUNTIME_DIR/evtol-sitl`` (a per-user directory by definition) or, without it,
``<tmp>/evtol-sitl-<uid>``. Creating it and checking that it is private is each writer's job (they refuse
different things: the token's directory must be closed to others, the record's not writable by them).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def runtime_dir() -> Path:
    """The per-user directory of the stack's runtime files (not created here)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return Path(runtime) / "evtol-sitl" if runtime else Path(tempfile.gettempdir()) / f"evtol-sitl-{os.getuid()}"
