"""Real ground-station clients against the live stack (issue 5, "Real clients work").

- MAVProxy (the real ``python -m MAVProxy.mavproxy``, driven through its stdin as a user types) on the GCS
  link: connect, the parameter download, ``param show``, ``param set``, ``arm throttle``, ``takeoff``, mode
  changes. What the vehicle did is checked by a passive pymavlink listener on the API link (it never sends).
- MAVSDK-Python (the native ``mavsdk`` >= 4 binding, its asyncio API) on the API link: connect, position /
  attitude / armed / in-air / flight-mode / health telemetry, parameters, ``action.arm``,
  ``set_takeoff_altitude``, ``takeoff``, the failure plugin (DENIED while SYS_FAILURE_EN is 0, then SUCCESS
  and the detector's STATUSTEXT), ``action.land`` until landed and disarmed. The MAVSDK session runs in its own
  process (``python -m tests.test_real_clients mavsdk-session ...``, also usable by hand against a running
  stack) so a crash or hang inside the client library cannot take pytest with it; it writes what it saw as
  JSON and the test asserts on that.

The plant starts on the ground at --speed-factor 1 (real time at most: on a loaded machine the simulation runs
slower, so every wait is on the vehicle's state with a generous wall-clock bound, never a fixed sleep). Every
process is started on free loopback ports through tests/procs.py and stopped at the end, threads are joined,
sockets closed. The clients are installed by `make venv` (pyproject dev extra; MAVProxy with --no-deps):
a missing client fails the test, it is not skipped.
docs/clients.md describes the same steps for a user, and what does not work and why.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.metadata
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from tests.procs import Stack, stack, wait  # noqa: E402

mav = mavutil.mavlink



def _major_version(dist: str) -> int | None:
    """The installed distribution's major version (None when it is not installed), without importing it."""
    try:
        return int(importlib.metadata.version(dist).split(".")[0])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return None


HAVE_MAVPROXY = importlib.util.find_spec("MAVProxy") is not None
# mavsdk >= 4 is the native binding (mavsdk.asyncio); mavsdk < 4 was the gRPC wrapper with another API.
HAVE_MAVSDK = (_major_version("mavsdk") or 0) >= 4

# MAVProxy's default module list without `terrain` (it fetches an SRTM tile list from terrain.ardupilot.org when
# it loads: this suite stays on loopback). Everything else a user gets by default is loaded.
MAVPROXY_MODULES = ("log,signing,wp,rally,fence,ftp,param,relay,tuneopt,arm,mode,calibration,rc,auxopt,misc,"
                    "cmdlong,battery,output,adsb,layout")
TAKEOFF_ALT_M = 3.0          # short flights: the climb is ~8 s of simulated time
ALT_TOL_M = 0.3
PAPER_MPC_N = 20.0           # autopilot/presets/paper.toml (Table 4)
FLIGHT_WAIT_S = 90.0         # wall-clock bound on one wait (the simulation may run below real time)
SESSION_S = 240.0            # wall-clock bound on a whole client session


# ------------------------------------------------------------------------------------------ pymavlink monitor
class Monitor:
    """A passive pymavlink listener on one autopilot link (it never sends, so the link keeps its default
    remote). A thread keeps the latest message of each type and every STATUSTEXT / PARAM_VALUE;
    ``wait_for(pred, timeout_s, what)`` blocks until ``pred(self)`` holds (evaluated under the lock)."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254, source_component=190)
        self.latest: dict[str, object] = {}
        self.texts: list[tuple[float, str]] = []
        self.params: list[tuple[str, float]] = []
        self.modes: list[str] = []
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="monitor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.2)
            except OSError:
                return
            if m is None or m.get_type() == "BAD_DATA":
                continue
            with self._cv:
                t = m.get_type()
                self.latest[t] = m
                if t == "STATUSTEXT":
                    self.texts.append((time.monotonic(), m.text))
                elif t == "PARAM_VALUE":
                    self.params.append((m.param_id, m.param_value))
                elif t == "HEARTBEAT":
                    mode = mavutil.mode_string_v10(m)
                    if not self.modes or self.modes[-1] != mode:
                        self.modes.append(mode)
                self._cv.notify_all()

    # ---- views (call with the lock held, i.e. from a wait_for predicate, or after close)
    def mode(self) -> str | None:
        hb = self.latest.get("HEARTBEAT")
        return None if hb is None else mavutil.mode_string_v10(hb)

    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def rel_alt_m(self) -> float:
        gp = self.latest.get("GLOBAL_POSITION_INT")
        return math.nan if gp is None else gp.relative_alt / 1000.0

    def prearm_ok(self) -> bool:
        ss = self.latest.get("SYS_STATUS")
        return ss is not None and bool(ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK)

    def holds(self, pred) -> bool:
        """``pred(self)`` now, under the lock."""
        with self._cv:
            return bool(pred(self))

    def summary(self) -> str:
        return (f"mode={self.mode()} armed={self.armed()} rel_alt={self.rel_alt_m():.2f} modes={self.modes} "
                f"texts={[t for _, t in self.texts][-8:]}")

    def wait_for(self, pred, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not pred(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"monitor: no '{what}' within {timeout_s} s: {self.summary()}")
                self._cv.wait(min(left, 0.5))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.conn.close()


# ------------------------------------------------------------------------------------------ MAVProxy driver
class MavProxy:
    """The real MAVProxy as a user runs it (``--master=udpin:...``), commands typed on its stdin, every output
    line kept with its arrival time. Registered with the Stack, so it is stopped with the other processes."""

    def __init__(self, st: Stack, port: int, workdir: Path) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(workdir))  # no ~/.mavinit.scr, no state in $HOME
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}", "--no-state",
             "--source-system=255", f"--default-modules={MAVPROXY_MODULES}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=workdir,
            env=env, start_new_session=True)
        st.procs.append(self.proc)
        self.lines: list[tuple[float, str]] = []
        self.log = workdir / "mavproxy.log"
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._read, name="mavproxy-stdout", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        with open(self.log, "w") as log:
            for line in self.proc.stdout:
                log.write(line)
                log.flush()
                with self._cv:
                    self.lines.append((time.monotonic(), line.rstrip("\n")))
                    self._cv.notify_all()

    def mark(self) -> int:
        """Index of the next output line (to expect only what comes after a command)."""
        with self._cv:
            return len(self.lines)

    def send(self, command: str) -> int:
        """Type one command; returns the mark before it."""
        at = self.mark()
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return at

    def find(self, pattern: str, since: int = 0) -> re.Match | None:
        with self._cv:
            for _, line in self.lines[since:]:
                m = re.search(pattern, line)
                if m is not None:
                    return m
        return None

    def expect(self, pattern: str, timeout_s: float, since: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for _, line in self.lines[since:]:
                    m = re.search(pattern, line)
                    if m is not None:
                        return m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    tail = "\n".join(line for _, line in self.lines[-25:])
                    raise AssertionError(f"MAVProxy: no /{pattern}/ within {timeout_s} s; last output:\n{tail}")
                self._cv.wait(min(left, 0.5))

    def close(self) -> None:
        """EOF on stdin ends MAVProxy (it unloads its modules); killed if it does not within 10 s."""
        with contextlib.suppress(OSError, ValueError):
            self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, 9)
            self.proc.wait(5)
        self._thread.join(5)


def test_mavproxy_connects_shows_and_sets_params_arms_takes_off_and_changes_mode(tmp_path):
    assert HAVE_MAVPROXY, "MAVProxy is not installed: make venv installs it"
    t0 = time.monotonic()
    with stack() as st:
        mon = Monitor(st.api_port)
        mp = None
        try:
            st.plant("--speed-factor", "1", log=tmp_path / "plant.log")
            st.autopilot(gcs=True, log=tmp_path / "ap.log")
            mp = MavProxy(st, st.gcs_port, tmp_path)
            mp.expect(r"Detected vehicle 1:1", 60)
            t_connect = time.monotonic()
            mon.wait_for(Monitor.prearm_ok, 60, "arming checks pass (SYS_STATUS PREARM_CHECK healthy)")

            at = mp.send("arm throttle")
            mp.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 20, at)
            mon.wait_for(Monitor.armed, 10, "armed")

            # MAVProxy's takeoff: COMMAND_LONG NAV_TAKEOFF param7 = 3, metres above home (docs/gcs.md section 5).
            at = mp.send(f"takeoff {TAKEOFF_ALT_M:g}")
            mp.expect(r"NAV_TAKEOFF: ACCEPTED", 20, at)
            mon.wait_for(lambda m: m.mode() == "TAKEOFF", 20, "mode TAKEOFF")

            # The parameter download runs meanwhile: MAVProxy first asks for ArduPilot's @PARAM/param.pck over
            # MAVLink FTP, which the vehicle does not have (NAK FileNotFound: its FTP server holds only the component
            # metadata, docs/gcs.md section 15), and falls back to PARAM_REQUEST_LIST.
            n_params = int(mp.expect(r"Received (\d+) parameters", 90).group(1))
            t_params = time.monotonic()
            at = mp.send("param show MPC_N")
            assert float(mp.expect(r"(?:^|\s)MPC_N\s+(-?[\d.]+)\s*$", 10, at).group(1)) == PAPER_MPC_N
            # param set: MAVProxy sends REAL32 (the type it saw); the answer goes out on every link.
            mp.send("param set MIS_TAKEOFF_ALT 7.5")
            mon.wait_for(lambda m: ("MIS_TAKEOFF_ALT", 7.5) in m.params, 20, "PARAM_VALUE MIS_TAKEOFF_ALT 7.5")

            mon.wait_for(lambda m: m.mode() == "LOITER", FLIGHT_WAIT_S, "takeoff complete: hover hold (LOITER)")
            mon.wait_for(lambda m: abs(m.rel_alt_m() - TAKEOFF_ALT_M) < ALT_TOL_M, 10, "at the takeoff altitude")
            t_hover = time.monotonic()

            # `bat`: MAVProxy's battery module shows BATTERY_STATUS's remaining charge (a full pack: 100%). Its
            # per-cell line needs `set numcells N` with N <= 50, and its status-bar voltage ArduPilot's
            # BATT_MONITOR parameter: neither fits a 216-cell pack (docs/clients.md).
            at = mp.send("bat")
            assert int(mp.expect(r"Flight battery:\s+(\d+)%", 10, at).group(1)) >= 99

            # `mode LAND`: MAVProxy 1.8.x passes pymavlink's px4_map tuple to set_mode(), which packs it as a float
            # and fails inside MAVProxy before anything is sent (docs/clients.md). Accept either outcome, so the
            # test keeps passing once MAVProxy is fixed.
            at = mp.send("mode LAND")
            mode_cmd_works = False
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                if mp.find(r"required argument is not a float", at) is not None:
                    break
                if mon.holds(lambda m: m.mode() == "LAND"):
                    mode_cmd_works = True
                    break
                time.sleep(0.1)
            else:
                raise AssertionError(f"`mode LAND`: neither a mode change nor MAVProxy's known error: {mon.summary()}")

            # The mode change every MAVProxy version can send: MAV_CMD_DO_SET_MODE with PX4's main/sub modes.
            if not mode_cmd_works:
                at = mp.send("long MAV_CMD_DO_SET_MODE 1 4 6")           # AUTO.LAND
                mp.expect(r"DO_SET_MODE: ACCEPTED", 20, at)
                mon.wait_for(lambda m: m.mode() == "LAND", 20, "mode LAND")
            at = mp.send("long MAV_CMD_DO_SET_MODE 1 3")                 # POSCTL: hover hold where the descent stops
            mp.expect(r"DO_SET_MODE: ACCEPTED", 20, at)
            mon.wait_for(lambda m: m.mode() == "LOITER", 20, "POSCTL accepted as hover hold (LOITER)")
            at = mp.send("long MAV_CMD_DO_SET_MODE 1 6")                 # OFFBOARD: not ours, refused
            mp.expect(r"DO_SET_MODE: DENIED", 20, at)
            assert mon.holds(lambda m: m.armed() and m.mode() == "LOITER")
            assert mp.find(r"fence breach") is None  # SYS_STATUS says the (absent) fence is not breached
        finally:
            if mp is not None:
                mp.close()
            mon.close()
    print(f"\nMAVProxy: connected {t_connect - t0:.1f} s, {n_params} params after {t_params - t_connect:.1f} s, "
          f"hover at {t_hover - t0:.1f} s, `mode` command works: {mode_cmd_works}, total {time.monotonic() - t0:.1f} s")


# ------------------------------------------------------------------------------------------ MAVSDK session
def _plain(obj):
    """A MAVSDK value as JSON: enums by name, objects by their attributes, NaN as None."""
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if hasattr(obj, "name") and isinstance(obj, int) and not isinstance(obj, bool):
        return obj.name
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if hasattr(obj, "__dict__"):
        return {k: _plain(v) for k, v in vars(obj).items() if not k.startswith("_")}
    return repr(obj)


class _Latest:
    """The latest value of each MAVSDK telemetry stream and the changes of the discrete ones, with waits."""

    TRACKED = ("armed", "in_air", "landed_state", "flight_mode")

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.values: dict[str, object] = {}
        self.changes: dict[str, list] = {k: [] for k in self.TRACKED}
        self.texts: list[tuple[float, str, str]] = []
        self._cv = asyncio.Condition()

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 3)

    async def follow(self, name: str, gen) -> None:
        async for v in gen:
            async with self._cv:
                self.values[name] = v
                if name in self.changes:
                    ch = self.changes[name]
                    if not ch or ch[-1][1] != _plain(v):
                        ch.append((self.now(), _plain(v)))
                if name == "status_text":
                    self.texts.append((self.now(), _plain(v.type), v.text))
                self._cv.notify_all()

    async def until(self, pred, timeout_s: float, what: str) -> None:
        async def _wait() -> None:
            async with self._cv:
                await self._cv.wait_for(lambda: pred(self.values))
        try:
            await asyncio.wait_for(_wait(), timeout_s)
        except TimeoutError:
            raise TimeoutError(f"no '{what}' within {timeout_s} s; changes {self.changes}") from None


async def _result(coro, timeout_s: float = 20.0) -> str:
    """Await a MAVSDK call: "SUCCESS", or the error's result name (ParamError, ActionError, FailureError)."""
    try:
        await asyncio.wait_for(coro, timeout_s)
        return "SUCCESS"
    except TimeoutError:
        return "CLIENT_TIMEOUT"
    except Exception as exc:  # noqa: BLE001 - MAVSDK errors carry .result
        res = getattr(exc, "result", None)
        return getattr(res, "name", repr(exc))


async def mavsdk_session(port: int, takeoff_alt_m: float, fail_power: float, wait_s: float, obs: dict) -> None:
    """Fly one session with MAVSDK on udpin://127.0.0.1:PORT; fills ``obs`` with what was seen (JSON-ready), so
    a caller that cancels the session still has everything up to there.

    Connect, wait until armable, read telemetry and parameters, set the takeoff altitude, inject a motor failure
    while SYS_FAILURE_EN = 0 (expect DENIED), arm, take off, hold, enable injection and set SYS_FAIL_PWR, inject
    motor 1 (FailureType.WRONG: MAVSDK sends no power fraction, the autopilot uses SYS_FAIL_PWR), wait for the
    detector's STATUSTEXT, land, wait until landed and disarmed. Each wait is bounded by ``wait_s``.
    """
    from mavsdk import log_subscribe
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.failure import FailureAsync, FailureType, FailureUnit
    from mavsdk.asyncio.plugins.info import InfoAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    t0 = time.monotonic()
    obs.update(stages=[], mavsdk_log=[])
    log_subscribe(lambda level, msg, file, line: (obs["mavsdk_log"].append(f"{level.name} {msg}"), True)[1])
    state = _Latest(t0)

    def stage(name: str, **info) -> None:
        obs["stages"].append({"t_s": state.now(), "stage": name, **{k: _plain(v) for k, v in info.items()}})

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        obs["mavsdk_version"] = await sdk.version()
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=wait_s)
        if system is None:
            raise TimeoutError(f"no autopilot on udpin://127.0.0.1:{port} within {wait_s} s")
        stage("connected", system_id=await system.get_system_id(), autopilot=await system.autopilot_type(),
              vehicle=await system.vehicle_type())
        tel, act, par = TelemetryAsync(system), ActionAsync(system), ParamAsync(system)
        fail, info = FailureAsync(system), InfoAsync(system)
        tasks = [asyncio.create_task(state.follow(name, getattr(tel, f"subscribe_{name}")()))
                 for name in ("position", "home", "attitude_euler", "attitude_quaternion", "armed", "in_air",
                              "landed_state", "flight_mode", "health", "status_text", "velocity_ned", "battery")]
        try:
            obs["version"] = _plain(await info.get_version())
            await state.until(lambda v: all(k in v for k in ("position", "attitude_euler", "attitude_quaternion",
                                                            "armed", "in_air", "flight_mode", "health", "battery")),
                              wait_s, "first telemetry")
            # Until its first BATTERY_STATUS MAVSDK takes the battery off SYS_STATUS (function UNKNOWN, and the
            # field's "unknown" 65535 mV read as 65.5 V): BATTERY_STATUS comes at 1 Hz (docs/clients.md).
            obs["battery_first"] = _plain(state.values["battery"])
            await state.until(lambda v: v["battery"].battery_function.name == "ALL", wait_s, "BATTERY_STATUS")
            await state.until(lambda v: v["health"].is_armable, wait_s, "health.is_armable")
            v = state.values
            stage("telemetry", position=v["position"], attitude_euler=v["attitude_euler"],
                  attitude_quaternion=v["attitude_quaternion"], armed=v["armed"], in_air=v["in_air"],
                  flight_mode=v["flight_mode"], health=v["health"], home=v.get("home"), battery=v.get("battery"))

            obs["MPC_N_float"] = await par.get_param_float("MPC_N")
            obs["MPC_N_int"] = await _result(par.get_param_int("MPC_N"))
            obs["set_takeoff_altitude"] = await _result(act.set_takeoff_altitude(takeoff_alt_m))
            obs["get_takeoff_altitude"] = await act.get_takeoff_altitude()
            obs["inject_disabled"] = await _result(fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.WRONG, 1))
            stage("params")

            obs["arm"] = await _result(act.arm())
            await state.until(lambda v: v["armed"], wait_s, "armed")
            # Home is set at arming: the relative altitude becomes 0 (before, it is the CG's height above the ground).
            await state.until(lambda v: abs(v["position"].relative_altitude_m) < 0.05, wait_s, "relative altitude 0")
            stage("armed", position=state.values["position"])
            obs["takeoff"] = await _result(act.takeoff())
            await state.until(lambda v: v["in_air"], wait_s, "in air")
            stage("in_air")
            await state.until(lambda v: v["flight_mode"] == FlightMode.HOLD, wait_s, "takeoff complete (HOLD)")
            await asyncio.sleep(1.0)  # a second of hover hold
            stage("hover", position=state.values["position"], attitude_euler=state.values["attitude_euler"],
                  velocity_ned=state.values.get("velocity_ned"), battery=state.values.get("battery"))

            obs["set_SYS_FAILURE_EN"] = await _result(par.set_param_float("SYS_FAILURE_EN", 1.0))
            obs["set_SYS_FAIL_PWR"] = await _result(par.set_param_float("SYS_FAIL_PWR", fail_power))
            n_texts = len(state.texts)
            obs["inject"] = await _result(fail.inject(FailureUnit.SYSTEM_MOTOR, FailureType.WRONG, 1))
            await state.until(lambda v: any("motor 1 lost power" in t for _, _, t in state.texts[n_texts:]),
                              wait_s, "the detector's STATUSTEXT")
            await asyncio.sleep(1.0)  # hover with the failure
            stage("failure_detected", position=state.values["position"],
                  attitude_euler=state.values["attitude_euler"])

            obs["land"] = await _result(act.land())
            await state.until(lambda v: v["flight_mode"] == FlightMode.LAND, wait_s, "LAND")
            await state.until(lambda v: not v["in_air"], wait_s, "landed (in_air False)")
            stage("landed", position=state.values["position"])
            await state.until(lambda v: not v["armed"], wait_s, "disarmed")
            stage("disarmed")
        except Exception as exc:  # noqa: BLE001 - report what was seen up to here
            obs["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            obs["changes"] = state.changes
            obs["texts"] = state.texts
            for plugin in (tel, act, par, fail, info):
                plugin.destroy()
    obs["total_s"] = state.now()


def _mavsdk_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.test_real_clients mavsdk-session",
                                 description="Fly one MAVSDK session against a running stack; write what it saw.")
    ap.add_argument("--port", type=int, default=14540, help="UDP port MAVSDK listens on (the API link's 14540)")
    ap.add_argument("--out", type=Path, default=None, help="write the observations here as JSON (else stdout)")
    ap.add_argument("--takeoff-alt", type=float, default=TAKEOFF_ALT_M, help="MIS_TAKEOFF_ALT, m above home")
    ap.add_argument("--fail-power", type=float, default=0.5, help="SYS_FAIL_PWR: motor 1's remaining power")
    ap.add_argument("--wait", type=float, default=FLIGHT_WAIT_S, help="bound on each wait, s")
    ap.add_argument("--total", type=float, default=SESSION_S, help="bound on the whole session, s")
    args = ap.parse_args(argv)
    obs: dict = {}
    try:
        asyncio.run(asyncio.wait_for(mavsdk_session(args.port, args.takeoff_alt, args.fail_power, args.wait, obs),
                                     args.total))
    except TimeoutError:
        obs["error"] = f"session not finished within {args.total} s"
    text = json.dumps(obs, indent=1)
    if args.out is None:
        print(text)
    else:
        args.out.write_text(text)
    return 1 if "error" in obs else 0


def test_mavsdk_connects_reads_telemetry_arms_takes_off_injects_a_motor_failure_and_lands(tmp_path):
    assert HAVE_MAVSDK, "MAVSDK-Python >= 4 is not installed: make venv installs it"
    out = tmp_path / "mavsdk.json"
    fail_power = 0.5
    t0 = time.monotonic()
    with stack() as st:
        st.plant("--speed-factor", "1", log=tmp_path / "plant.log")
        st.autopilot(gcs=True, log=tmp_path / "ap.log")
        client = st.start("tests.test_real_clients", "mavsdk-session", "--port", str(st.api_port), "--out", str(out),
                          "--fail-power", str(fail_power), "--wait", str(FLIGHT_WAIT_S), log=tmp_path / "mavsdk.log")
        rc = wait(client, SESSION_S + 30)
    assert out.exists(), (tmp_path / "mavsdk.log").read_text()[-3000:]
    obs = json.loads(out.read_text())
    assert rc == 0 and "error" not in obs, (obs.get("error"), obs["stages"], obs["changes"], obs["mavsdk_log"][-30:])
    stages = {s["stage"]: s for s in obs["stages"]}

    # Identity: a PX4 multicopter, system 1; AUTOPILOT_VERSION read by the info plugin.
    assert stages["connected"]["system_id"] == 1
    assert stages["connected"]["autopilot"] == "PX4" and stages["connected"]["vehicle"] == "MULTICOPTER"
    assert obs["version"]["flight_sw_major"] == 0 and obs["version"]["flight_sw_minor"] == 1

    # Telemetry on the ground: home position, level attitude, disarmed, not in air, MANUAL, healthy and armable.
    tel = stages["telemetry"]
    pos, att, q = tel["position"], tel["attitude_euler"], tel["attitude_quaternion"]
    assert pos["latitude_deg"] == pytest.approx(47.3977, abs=1e-3) and pos["longitude_deg"] == pytest.approx(8.5456,
                                                                                                              abs=1e-3)
    # On the ground the vehicle is at home: HOME_ALT_M, relative altitude 0 (home is provisional until arming,
    # so nothing jumps when the vehicle arms).
    assert pos["absolute_altitude_m"] == pytest.approx(488.0, abs=0.05)
    assert pos["relative_altitude_m"] == pytest.approx(0.0, abs=0.05)
    assert abs(att["roll_deg"]) < 0.5 and abs(att["pitch_deg"]) < 0.5
    assert math.hypot(q["w"], q["x"], q["y"], q["z"]) == pytest.approx(1.0, abs=1e-4)
    assert tel["armed"] is False and tel["in_air"] is False and tel["flight_mode"] == "MANUAL"
    assert all(tel["health"].values()), tel["health"]

    # The pack (BATTERY_STATUS): full on the ground, and in the hover its voltage sags and charge is drawn.
    ground_bat, hover_bat = tel["battery"], stages["hover"]["battery"]
    print(f"\nMAVSDK battery on the ground {ground_bat}, hovering {hover_bat}")
    assert ground_bat is not None and hover_bat is not None, obs["stages"]
    # From BATTERY_STATUS (function ALL), never from SYS_STATUS, whose voltage field cannot hold 903 V.
    assert ground_bat["id"] == 0 and ground_bat["battery_function"] == "ALL" and ground_bat["remaining_percent"] >= 99
    assert ground_bat["voltage_v"] == pytest.approx(216 * 4.18, rel=0.01)  # at rest: the open-circuit voltage
    assert hover_bat["voltage_v"] < 0.97 * ground_bat["voltage_v"]  # the sag under about 400 kW
    assert hover_bat["capacity_consumed_ah"] > ground_bat["capacity_consumed_ah"]

    # Parameters: floats work; the int call reports WRONG_TYPE (every parameter is REAL32, docs/gcs.md section 6).
    assert obs["MPC_N_float"] == PAPER_MPC_N
    assert obs["MPC_N_int"] in ("WRONG_TYPE", "SUCCESS")
    assert obs["set_takeoff_altitude"] == "SUCCESS" and obs["get_takeoff_altitude"] == TAKEOFF_ALT_M
    assert obs["inject_disabled"] == "DENIED"  # SYS_FAILURE_EN = 0: PX4's gate

    # Arm, take off to MIS_TAKEOFF_ALT, hold there.
    assert obs["arm"] == "SUCCESS" and obs["takeoff"] == "SUCCESS"
    assert stages["armed"]["position"]["relative_altitude_m"] == pytest.approx(0.0, abs=0.05)  # home set at arming
    hover = stages["hover"]
    assert hover["position"]["relative_altitude_m"] == pytest.approx(TAKEOFF_ALT_M, abs=ALT_TOL_M)
    assert abs(hover["attitude_euler"]["roll_deg"]) < 2 and abs(hover["attitude_euler"]["pitch_deg"]) < 2
    modes = [m for _, m in obs["changes"]["flight_mode"]]
    assert modes[:3] == ["MANUAL", "TAKEOFF", "HOLD"], modes
    assert [a for _, a in obs["changes"]["armed"]] == [False, True, False]
    assert [a for _, a in obs["changes"]["in_air"]] == [False, True, False]

    # The failure plugin: SUCCESS once enabled; the detector finds motor 1 at SYS_FAIL_PWR from ESC telemetry.
    assert obs["set_SYS_FAILURE_EN"] == "SUCCESS" and obs["set_SYS_FAIL_PWR"] == "SUCCESS"
    assert obs["inject"] == "SUCCESS"
    lost = [(sev, t) for _, sev, t in obs["texts"] if "motor 1 lost power" in t]
    pct = int(re.search(r"(\d+)% left", lost[0][1]).group(1))
    assert abs(pct - 100 * fail_power) <= 5, lost
    assert lost[0][0] == "CRITICAL", lost  # MAVSDK's StatusTextType: what QGroundControl shows prominently
    assert len([t for _, _, t in obs["texts"] if "motor 1" in t]) <= 3, obs["texts"]  # reported once, not per change
    assert stages["failure_detected"]["position"]["relative_altitude_m"] == pytest.approx(TAKEOFF_ALT_M, abs=0.5)

    # Land in place, touch down, disarm by itself.
    assert obs["land"] == "SUCCESS"
    assert "LAND" in modes[modes.index("HOLD"):]
    assert stages["landed"]["position"]["relative_altitude_m"] == pytest.approx(0.0, abs=0.2)
    print(f"\nMAVSDK {obs['mavsdk_version']}: " + ", ".join(f"{s['stage']} {s['t_s']:.1f} s" for s in obs["stages"])
          + f"; test {time.monotonic() - t0:.1f} s")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "mavsdk-session":
        sys.exit(_mavsdk_main(sys.argv[2:]))
    sys.exit("usage: python -m tests.test_real_clients mavsdk-session [--port 14540] [--out FILE.json] ...")
