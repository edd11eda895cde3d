"""The CAN motor bus: typed ESC frames, their codec through the one DBC file, and step accounting.

The layout of every frame (ids, bit positions, scaling, ranges, cycle times) lives only in
``evtol/wire/motor_bus.dbc`` (package data of ``evtol.wire``, loaded with ``importlib.resources``).
The status bits (``EscFlags``) and the rotor count (``N_ESC``, ``evtol.messages.N_ROTORS``) are
``evtol.messages``'; they are re-exported here.

Modules (every public name is re-exported here; import from ``evtol.wire.motor_bus``):

- ``frames``: ``EscCommand`` (autopilot -> ESC i, 0x100 + i, every 1 ms), ``EscStatus`` (ESC i ->
  autopilot, 0x200 + i, every 1 ms), ``EscElectrical`` (ESC i -> autopilot, 0x210 + i, 100 ms),
  validated at construction; ``STEP_MODULUS`` (steps travel modulo 2**32).
- ``codec``: ``load_database()`` and ``MotorBusCodec``, whose per-frame encoders and decoders and per-step
  packers (``pack_step``) are compiled from the loaded DBC by ``codegen`` (``encode(frame) -> can.Message``
  raises ValueError outside the DBC range; ``decode(msg) -> frame | None`` never raises and counts rejections
  in ``DecodeStats``).
- ``steps``: ``StepTracker`` (lost, duplicate and out-of-order steps per ESC, modulo 2**32),
  ``StepCollector`` (the lockstep gate: one frame per ESC for the expected step) and ``StatusFill``
  (each ESC's newest status, to stand in for one lost on the bus).
- ``impairment``: ``BusImpairment`` (fractions of frames lost, duplicated, delayed) and ``FateDrawer``
  (the seeded, counter-based draws the plant applies to the bus in both directions).
"""

from evtol.messages import N_ROTORS as N_ESC
from evtol.messages import EscFlags
from evtol.wire.motor_bus.codec import (
    COMMAND_ID_BASE,
    DBC_RESOURCE,
    ELECTRICAL_ID_BASE,
    STATUS_ID_BASE,
    DecodeStats,
    MotorBusCodec,
    load_database,
)
from evtol.wire.motor_bus.frames import STEP_MODULUS, EscCommand, EscElectrical, EscFrame, EscStatus
from evtol.wire.motor_bus.impairment import BusImpairment, Fate, FateDrawer, ImpairmentCounts
from evtol.wire.motor_bus.steps import StatusFill, StepCollector, StepCounts, StepEvent, StepTracker

__all__ = [
    "COMMAND_ID_BASE",
    "DBC_RESOURCE",
    "ELECTRICAL_ID_BASE",
    "N_ESC",
    "STATUS_ID_BASE",
    "STEP_MODULUS",
    "BusImpairment",
    "DecodeStats",
    "EscCommand",
    "EscElectrical",
    "EscFlags",
    "EscFrame",
    "EscStatus",
    "Fate",
    "FateDrawer",
    "ImpairmentCounts",
    "StatusFill",
    "MotorBusCodec",
    "StepCollector",
    "StepCounts",
    "StepEvent",
    "StepTracker",
    "load_database",
]
