"""The autopilot shell's command output: whatever the cores hand it, the ESCs get finite commands inside
[0, wire maximum] (NaN, inf and negatives as 0), and the detector is told what was really sent."""

from __future__ import annotations

import math

import numpy as np

from autopilot.app import Autopilot, AutopilotOptions
from autopilot.controller import HoverController
from autopilot.detector import FaultDetector
from evtol.airframe import load_airframe
from evtol.wire.motor_bus import EscCommand


class _CapturingBus:
    def __init__(self) -> None:
        self.sent: list = []

    def send_batch(self, msgs) -> None:
        self.sent.extend(msgs)


def test_commands_on_the_bus_are_finite_non_negative_and_inside_the_wire_range():
    af = load_airframe()
    app = Autopilot(HoverController(af), FaultDetector(af), AutopilotOptions())
    bus = _CapturingBus()
    app.can = bus
    wire_max = app.codec.signal_range(EscCommand, "u_rad_s2")[1]
    u = np.array([math.nan, math.inf, -math.inf, -3.0, 87.5, 1e9])
    sent = app._send(42, u)
    frames = [app.codec.decode(m) for m in bus.sent]
    assert [f.esc for f in frames] == [1, 2, 3, 4, 5, 6] and all(f.step == 42 for f in frames)
    got = np.array([f.u_rad_s2 for f in frames])
    assert np.array_equal(sent, [0.0, 0.0, 0.0, 0.0, 87.5, wire_max])
    assert np.allclose(got, sent, atol=1e-4)  # the wire's resolution
