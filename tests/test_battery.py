"""The battery: the plant's pack (sitl.battery), the autopilot's monitor (autopilot.battery), the low and critical
levels (a warning, then a landing and a disarm), and what a ground station receives of it."""

from __future__ import annotations

import json
import math
import os
import time
import tomllib
from importlib import resources

import numpy as np
import pytest

from autopilot.battery import BatteryConfig, BatteryLevel, BatteryMonitor
from autopilot.commander import Phase
from autopilot.core import FlightCore, KnownStatus
from evtol.airframe import airframe_from_dict, load_airframe
from evtol.messages import ELECTRICAL_EVERY, STEP_S, Severity
from sitl.battery import BatteryPack
from sitl.plant_core import NonlinearPlant, PlantConfig
from sitl.run import build_controller
from tests.procs import stack, wait

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402


def af_R(airframe) -> float:
    return float(airframe.battery_resistance_ohm)


def _small_pack_toml(energy_Wh: float) -> str:
    """The packaged airframe file with a smaller pack (the tests' airframe: levels reached in seconds)."""
    text = resources.files("evtol.data").joinpath("hexa_evtol.toml").read_text()
    old = "battery_energy_Wh = { value = 150000.0,"
    assert old in text
    return text.replace(old, f"battery_energy_Wh = {{ value = {energy_Wh},")


def test_the_pack_sags_under_load_and_gives_its_energy_at_open_circuit_voltage(airframe):
    pack = BatteryPack(airframe)
    ocv = pack.ocv_V()
    assert ocv == pytest.approx(216 * 4.18)
    v, i = pack.terminal(404e3)
    assert v == pytest.approx(ocv - airframe.battery_resistance_ohm * i) and 0.9 * ocv < v < ocv  # a few % sag
    assert v * i == pytest.approx(404e3)
    # Discharged at a constant 200 kW to empty: it delivers its energy (at OCV) and its charge.
    small = BatteryPack(airframe.replace(battery_energy_Wh=1000.0))
    steps = 0
    while small.soc > 0.0 and steps < 100_000:
        small.step(200e3, 0.01)
        steps += 1
    assert small.soc == 0.0
    assert small.energy_used_Wh == pytest.approx(1000.0, rel=0.01)
    assert small.charge_used_Ah == pytest.approx(airframe.replace(battery_energy_Wh=1000.0).battery_capacity_Ah,
                                                 rel=0.01)
    s = BatteryPack(airframe)
    ocv0 = s.ocv_V()
    s.step(1e9, 0.001)  # beyond OCV^2 / 4R: counted, delivered at the maximum (half the open-circuit voltage)
    assert s.overloads == 1 and s.state().voltage_V == pytest.approx(0.5 * ocv0, rel=1e-12)


def test_the_monitor_reads_the_charge_off_the_voltage_then_counts_it(airframe):
    mon = BatteryMonitor(airframe)
    pl = NonlinearPlant(PlantConfig(airframe=airframe, altitude_m=50.0, battery_soc=0.6))
    u = np.full(6, airframe.hover_input_rad_s2)
    for k in range(20_001):
        if k % ELECTRICAL_EVERY == 0:
            st = mon.update(k * STEP_S, pl.electrical())
        pl.step(u)
    assert st.remaining == pytest.approx(pl.battery.soc, abs=2e-3)  # first reading from the OCV curve, then counted
    assert st.charge_used_Ah == pytest.approx(pl.battery.charge_used_Ah, rel=0.01)  # one 100 ms report short
    # The monitor counts the energy at the terminals (V I), the pack the energy out of the cells (OCV I):
    # their ratio is the sag V / OCV (the R I^2 lost inside the pack).
    b = pl.battery.state()
    assert st.energy_used_Wh / pl.battery.energy_used_Wh == pytest.approx(b.voltage_V / b.ocv_V, rel=0.01)
    assert b.voltage_V / b.ocv_V < 0.97
    # Endurance: the energy the cells hold over what they give, the terminal power plus R I^2.
    cells_W = (st.voltage_V + af_R(airframe) * st.current_A) * st.current_A
    assert cells_W == pytest.approx(b.ocv_V * b.current_A, rel=1e-3)
    assert st.endurance_s / 3600.0 == pytest.approx(pl.battery.energy_left_Wh / cells_W, rel=0.01)
    assert st.level is BatteryLevel.OK
    with pytest.raises(ValueError, match="BAT_CRIT_THR"):
        BatteryConfig(low_threshold=0.12, critical_threshold=0.2)


def test_a_hover_down_to_the_critical_level_warns_then_lands_and_disarms_in_process():
    af = airframe_from_dict(tomllib.loads(_small_pack_toml(20000.0)), "small pack")
    pl = NonlinearPlant(PlantConfig(airframe=af, altitude_m=af.gear_height_m + 2.5, ground=True, battery_soc=0.2))
    core = FlightCore(af, build_controller(af, "ampc", "paper"), KnownStatus())
    events, phases = [], []
    for k in range(60_000):
        el = pl.electrical() if k % ELECTRICAL_EVERY == 0 else None
        out = core.step(k * STEP_S, pl.design_state(), pl.telemetry(), el)
        events += [(k * STEP_S, e) for e in out.events]
        phases.append(out.commander.phase)
        pl.step(out.u)
        if out.commander.phase is Phase.DISARMED and k > 1000:
            break
    texts = [(round(t, 1), e.source, e.severity, e.text) for t, e in events]
    low = [e for e in texts if e[1] == "battery" and e[2] is Severity.WARNING]
    crit = [e for e in texts if e[1] == "battery" and e[2] is Severity.CRITICAL]
    assert len(low) == 1 and low[0][3].startswith("battery low: 15% left"), texts
    assert len(crit) == 1 and crit[0][3].startswith("battery critical: 7% left") and "landing" in crit[0][3]
    assert low[0][0] < crit[0][0]
    i_land = phases.index(Phase.LAND)
    assert i_land * STEP_S == pytest.approx(crit[0][0], abs=0.01) and core.counters.battery_landings == 1
    assert phases[-1] is Phase.DISARMED and Phase.ARMED_IDLE in phases[i_land:]  # touchdown, then disarmed
    assert pl.gear_loads().weight_on_wheels and pl.battery.soc > 0.0


def test_battery_levels_over_the_two_processes_reach_the_ground_station(tmp_path):
    """A small pack (the test's airframe file, given to both processes) hovering from 18% charge: the ground
    station gets BATTERY_STATUS and SYS_STATUS with the pack, the low warning, the critical STATUSTEXT, the
    landing and, on the ground, the disarm."""
    path = tmp_path / "small_pack.toml"
    path.write_text(_small_pack_toml(20000.0))
    metrics_path = tmp_path / "m.json"
    mav = mavutil.mavlink
    with stack() as st:
        plant = st.plant("--air-start", "4", "--airframe", str(path), "--battery-soc", "0.18", "--duration", "28",
                         "--speed-factor", "max", "--metrics-json", str(metrics_path), log=tmp_path / "plant.log")
        st.autopilot("--reconnect-timeout", "2", "--airframe", str(path), gcs=True, log=tmp_path / "ap.log")
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{st.gcs_port}", source_system=255, source_component=190)
        assert conn.wait_heartbeat(timeout=60) is not None
        texts, bat, sys_status, disarmed = [], None, None, False
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not disarmed:
            m = conn.recv_match(type=["STATUSTEXT", "BATTERY_STATUS", "SYS_STATUS", "HEARTBEAT"], blocking=True,
                                timeout=0.5)
            if m is None:
                continue
            t = m.get_type()
            if t == "STATUSTEXT":
                texts.append(m.text)
            elif t == "BATTERY_STATUS":
                bat = bat or m
            elif t == "SYS_STATUS":
                sys_status = sys_status or (m if bat is not None else None)  # once the pack is known
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1 and texts and any("critical" in x for x in texts):
                disarmed = not (m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        conn.close()
        assert wait(plant, 120) == 0
    assert any(x.startswith("battery low: 15% left") for x in texts), texts
    assert any(x.startswith("battery critical: 7% left") and "landing" in x for x in texts), texts
    assert any("touchdown" in x for x in texts) and disarmed, texts
    assert bat is not None and 16 <= bat.battery_remaining <= 18 and bat.current_consumed >= 0
    assert sum(v for v in bat.voltages if v != 65535) + sum(bat.voltages_ext) == pytest.approx(216 * 3.55e3, rel=0.1)
    assert sys_status.onboard_control_sensors_present & mav.MAV_SYS_STATUS_SENSOR_BATTERY
    assert 16 <= sys_status.battery_remaining <= 18
    energy = json.loads(metrics_path.read_text())["energy"]
    assert energy["soc_start"] == 0.18 and 0.0 < energy["soc_end"] < 0.07
    assert energy["hover_power_after_kW"] < 1.0 and energy["endurance_after_min"] is None  # landed: no hover
    assert not math.isnan(energy["energy_used_Wh"])


def test_the_packaged_airframe_holds_every_battery_parameter_with_its_source():
    data = tomllib.loads(resources.files("evtol.data").joinpath("hexa_evtol.toml").read_text())
    assert set(data["battery"]) == {"battery_energy_Wh", "battery_cells_series", "battery_cell_ocv_V",
                                    "battery_resistance_ohm", "battery_soc_initial"}
    assert all(e["source"].startswith("assumed") for e in data["battery"].values())
    assert load_airframe().battery_capacity_Ah == pytest.approx(150000.0 / (216 * 3.71), rel=0.01)
