"""Loss and disorder on the motor bus, as the plant simulates them: ``BusImpairment`` and ``draw_fates``.

Each frame crossing the bus in a given direction gets one fate, drawn from one uniform number u:
``LOST`` (u < loss), ``DUPLICATED`` (delivered twice, u < loss + duplicate), ``DELAYED`` (held for 1..
``max_delay_steps`` steps, then delivered; u < loss + duplicate + delay), else ``DELIVERED``. The
draws are a pure function of (seed, direction, step, attempt): a numpy Generator on the counter-based
Philox bit generator with key (seed, direction + 2 attempt) and counter (step, 0, 0, 0), so a run is
reproducible bit for bit whatever the wall clock does, and a step published again (``attempt`` + 1)
gets fresh draws. (Setting a Philox state costs ~15 us; seeding a new Generator per step ~100 us.)

Directions: ``DOWN`` (ESC -> autopilot: ``EscStatus``, ``EscElectrical``; one draw per frame of the
step's batch, in order) and ``UP`` (autopilot -> ESC: ``EscCommand``; one draw per ESC of the step,
so the same command sent twice meets the same fate).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

DOWN = 0  # ESC -> autopilot
UP = 1  # autopilot -> ESC


class Fate(enum.IntEnum):
    DELIVERED = 0
    LOST = 1
    DUPLICATED = 2
    DELAYED = 3


@dataclass(frozen=True)
class BusImpairment:
    """Fractions of motor-bus frames lost, duplicated and delayed (each in [0, 1], their sum <= 1).

    loss, duplicate, delay: fractions of frames (per direction); max_delay_steps: a delayed frame is held
    for a uniform 1..max_delay_steps steps (1 ms each); seed: the draws' seed (>= 0), independent of the
    plant's noise seed, so turning impairment on changes nothing else.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    delay: float = 0.0
    max_delay_steps: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "delay"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"CAN {name} fraction must be in [0, 1], got {v!r}")
        if self.loss + self.duplicate + self.delay > 1.0 + 1e-12:
            raise ValueError(f"CAN loss + duplicate + delay fractions must be <= 1, got "
                             f"{self.loss} + {self.duplicate} + {self.delay}")
        if type(self.max_delay_steps) is not int or not 1 <= self.max_delay_steps <= 1000:
            raise ValueError(f"CAN max delay must be 1..1000 steps, got {self.max_delay_steps!r}")
        if type(self.seed) is not int or self.seed < 0:
            raise ValueError(f"CAN impairment seed must be an int >= 0, got {self.seed!r}")

    @property
    def active(self) -> bool:
        """True if any frame can be lost, duplicated or delayed."""
        return self.loss > 0 or self.duplicate > 0 or self.delay > 0


class FateDrawer:
    """``draw(direction, step, attempt, n)`` -> (fate (n,) int8 of ``Fate`` values, delay (n,) int64 steps,
    0 unless DELAYED). A pure function of (impairment, direction, step, attempt, n): the drawer only
    keeps one Philox generator to re-key (no state carries from one draw to the next)."""

    def __init__(self, imp: BusImpairment) -> None:
        self.imp = imp
        self._bits = np.random.Philox(key=0)
        self._rng = np.random.Generator(self._bits)
        self._state = self._bits.state

    def draw(self, direction: int, step: int, attempt: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        if direction not in (DOWN, UP) or not 0 <= step < 2**64 or not 0 <= attempt < 2**62 or n < 0:
            raise ValueError(f"bad draw: direction {direction}, step {step}, attempt {attempt}, n {n}")
        st = self._state
        st["state"] = {"counter": np.array([step, 0, 0, 0], dtype=np.uint64),
                       "key": np.array([self.imp.seed % 2**64, direction + 2 * attempt], dtype=np.uint64)}
        st["buffer_pos"] = 4
        st["has_uint32"] = 0
        self._bits.state = st
        return _fates(self.imp, self._rng, n)


def draw_fates(imp: BusImpairment, direction: int, step: int, attempt: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``FateDrawer(imp).draw(direction, step, attempt, n)`` (one-off; keep a FateDrawer for many)."""
    return FateDrawer(imp).draw(direction, step, attempt, n)


def _fates(imp: BusImpairment, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    # one uniform per frame (then one uniform per delayed frame for its delay): per-element Python is
    # faster than numpy's fancy indexing for the 6..12 frames of a step
    a, b, c = imp.loss, imp.loss + imp.duplicate, imp.loss + imp.duplicate + imp.delay
    fate = [Fate.LOST if x < a else Fate.DUPLICATED if x < b else Fate.DELAYED if x < c else Fate.DELIVERED
            for x in rng.random(n).tolist()]
    delay = [0] * n
    if Fate.DELAYED in fate:
        d = imp.max_delay_steps
        for i, f in enumerate(fate):
            if f == Fate.DELAYED:
                delay[i] = 1 + min(d - 1, int(rng.random() * d))
    return np.array(fate, dtype=np.int8), np.array(delay, dtype=np.int64)


@dataclass
class ImpairmentCounts:
    """What the impairment did in one direction (mutable; the plant updates it)."""

    frames: int = 0  # frames that met a fate
    lost: int = 0
    duplicated: int = 0
    delayed: int = 0

    def add(self, fate: np.ndarray) -> None:
        """Count the fates of one draw."""
        self.frames += len(fate)
        if len(fate):
            counts = np.bincount(fate, minlength=4)
            self.lost += int(counts[Fate.LOST])
            self.duplicated += int(counts[Fate.DUPLICATED])
            self.delayed += int(counts[Fate.DELAYED])
