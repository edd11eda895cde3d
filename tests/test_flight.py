"""A whole flight with pymavlink as the ground station, against the real plant and autopilot processes.

Ground start, parameters listed and set, arm, take off, failure injection DENIED while SYS_FAILURE_EN
is 0 and ACCEPTED once it is 1, the detector's STATUSTEXT, hover hold, land, disarm; a tlog recorded
by `python -m gcs_tools record` on the API link reads back with pymavlink with no sequence gaps.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.procs import REPO, stack

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink


class Gcs:
    def __init__(self, port: int) -> None:
        self.c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.texts: list[str] = []
        self.last: dict[str, object] = {}

    def recv(self, types, timeout_s: float):
        m = self.c.recv_match(type=types, blocking=True, timeout=timeout_s)
        return m

    def pump(self, until, timeout_s: float, what: str):
        """Read everything until ``until()`` is true (bounded)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.c.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                t = m.get_type()
                self.last[t] = m
                if t == "STATUSTEXT":
                    self.texts.append(m.text)
            if until():
                return
        raise AssertionError(f"timed out waiting for {what}; texts: {self.texts[-8:]}")

    def command(self, cmd: int, params, timeout_s: float = 20.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.c.mav.command_long_send(1, 1, cmd, 0, *p)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.c.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            self.last[m.get_type()] = m
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            if m.get_type() == "COMMAND_ACK" and m.command == cmd and m.result != mav.MAV_RESULT_IN_PROGRESS:
                return m.result
        raise AssertionError(f"no COMMAND_ACK for {cmd}")

    def params(self, timeout_s: float = 30.0) -> dict[str, float]:
        self.c.mav.param_request_list_send(1, 1)
        got: dict[int, tuple[str, float]] = {}
        count = None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (count is None or len(got) < count):
            m = self.c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None:
                count = m.param_count
                got[m.param_index] = (m.param_id, m.param_value)
        assert count is not None and sorted(got) == list(range(count)), (count, len(got))
        return dict(got.values())

    def set_param(self, name: str, value: float) -> float:
        self.c.mav.param_set_send(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            m = self.c.recv_match(type=["PARAM_VALUE", "STATUSTEXT"], blocking=True, timeout=0.5)
            if m is not None and m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            elif m is not None and m.param_id == name:
                return m.param_value
        raise AssertionError(f"no PARAM_VALUE for {name}")


def _rel_alt(g: Gcs) -> float:
    lp = g.last.get("LOCAL_POSITION_NED")
    return -lp.z if lp is not None else float("nan")


def _landed(g: Gcs) -> int | None:
    es = g.last.get("EXTENDED_SYS_STATE")
    return None if es is None else es.landed_state


def _armed(g: Gcs) -> bool:
    hb = g.last.get("HEARTBEAT")
    return bool(hb is not None and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def test_ground_station_flies_a_failure_mission_and_the_tlog_reads_back_without_gaps(tmp_path):
    tlog = tmp_path / "flight.tlog"
    inject = [mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_WRONG, 1, 0.33]
    with stack() as st:
        st.plant("--duration", "200", "--speed-factor", "max", log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "3", gcs=True, log=tmp_path / "ap.log")
        rec = subprocess.Popen([sys.executable, "-m", "gcs_tools", "record", "--port", str(st.api_port),
                                "--out", str(tlog), "--duration", "150"], cwd=REPO, start_new_session=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        st.procs.append(rec)
        g = Gcs(st.gcs_port)
        g.pump(lambda: "LOCAL_POSITION_NED" in g.last and "HEARTBEAT" in g.last, 60, "telemetry")
        assert not _armed(g) and _landed(g) == mav.MAV_LANDED_STATE_ON_GROUND

        params = g.params()
        assert params["MPC_N"] == 20 and params["SYS_FAILURE_EN"] == 0
        assert g.set_param("MPC_NC", 4) == 4  # accepted and echoed
        assert g.set_param("MPC_NC", float("nan")) == 4  # refused: the old value is echoed
        g.pump(lambda: any("MPC_NC" in t for t in g.texts), 10, "the refusal STATUSTEXT")

        assert g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == mav.MAV_RESULT_ACCEPTED
        assert g.command(mav.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, float("nan"), float("nan"), float("nan"), 10.0]) \
            == mav.MAV_RESULT_ACCEPTED
        g.pump(lambda: _landed(g) == mav.MAV_LANDED_STATE_IN_AIR and abs(_rel_alt(g) - 10.0) < 0.3, 120,
               "hover at 10 m")

        assert g.command(mav.MAV_CMD_INJECT_FAILURE, inject) == mav.MAV_RESULT_DENIED
        assert g.set_param("SYS_FAILURE_EN", 1) == 1
        assert g.command(mav.MAV_CMD_INJECT_FAILURE, inject) == mav.MAV_RESULT_ACCEPTED
        g.pump(lambda: any("motor 1 lost power" in t for t in g.texts), 30, "the detection STATUSTEXT")
        t_detect = time.monotonic()
        g.pump(lambda: time.monotonic() - t_detect > 8.0, 20, "8 s of hover after the failure")
        assert abs(_rel_alt(g) - 10.0) < 0.5, _rel_alt(g)  # holds hover with motor 1 at 33%

        assert g.command(mav.MAV_CMD_NAV_LAND, []) == mav.MAV_RESULT_ACCEPTED
        g.pump(lambda: _landed(g) == mav.MAV_LANDED_STATE_ON_GROUND and not _armed(g), 120, "landed and disarmed")
        g.c.close()
        rec.send_signal(signal.SIGINT)
        rec.wait(15)

    # The tlog reads back with pymavlink's own reader (what mavlogdump.py uses), with no sequence gaps.
    log = mavutil.mavlink_connection(str(tlog))
    n, last_seq, gaps, types, named = 0, {}, 0, set(), set()
    while (m := log.recv_match()) is not None:
        if m.get_type() == "NAMED_VALUE_FLOAT":
            named.add(m.name)
        if m.get_type() == "BAD_DATA":
            pytest.fail("bad data in the tlog")
        key = (m.get_srcSystem(), m.get_srcComponent())
        if key in last_seq and m.get_seq() != (last_seq[key] + 1) % 256:
            gaps += 1
        last_seq[key] = m.get_seq()
        types.add(m.get_type())
        n += 1
    assert n > 1000 and gaps == 0
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "STATUSTEXT"} <= types
    # The MPC's eq. (15) references are streamed while it flies, so Fig. 9's dashed lines can be drawn.
    assert {"REF_VZ", "REF_Q", "REF_P", "REF_R", "MOT1_PWR", "FD_PWR"} <= named
    from gcs_tools.flightlog import load_flight

    flight = load_flight(tlog)
    assert flight.refs.shape[0] > 100 and np.all(np.isfinite(flight.refs))
    assert np.max(np.abs(flight.refs[:, 1:])) <= 0.03 + 1e-6  # Table 4: rate references within +-0.03 rad/s
