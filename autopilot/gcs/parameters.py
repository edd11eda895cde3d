"""The ground-station endpoint's own parameters, declared here beside the endpoint that reads them.

The endpoint (and the vehicle view) read these from the parameter store at every use, so a PARAM_SET takes
effect at the next message: the failure-injection gate and its default power (SYS_*), the home position
(HOME_*), the telemetry rates of each stream group (GCS_RATE_*, overridable per link by
MAV_CMD_SET_MESSAGE_INTERVAL). Every other parameter is declared on the configuration that uses it;
``autopilot.tunables`` collects them all in wire order.
"""

from __future__ import annotations

from autopilot.params import ParamDef

_RATE_MAX_HZ = 1000.0  # the autopilot loop runs at 1 kHz; a faster stream is not possible


def _f(name: str, default: float, lo: float, hi: float, unit: str, description: str, group: str) -> ParamDef:
    return ParamDef(name, "float", default, lo, hi, unit, description, group)


def _i(name: str, default: int, lo: int, hi: int, unit: str, description: str, group: str) -> ParamDef:
    return ParamDef(name, "int", default, lo, hi, unit, description, group)


#: SYS_*, HOME_*, GCS_RATE_*, in wire order.
ENDPOINT_PARAMS: tuple[ParamDef, ...] = (
    # --- System
    _i("SYS_FAILURE_EN", 0, 0, 1, "bool",
       "Failure-injection gate as in PX4: MAV_CMD_INJECT_FAILURE is DENIED while 0", "SYS"),
    _f("SYS_FAIL_PWR", 0.33, 0.0, 1.0, "",
       "Remaining power fraction for an INJECT_FAILURE of type WRONG that carries no param4 (e.g. MAVSDK)", "SYS"),
    # --- Home position (PX4 SITL's default home)
    _f("HOME_LAT_DEG", 47.397742, -90.0, 90.0, "deg", "Home latitude (WGS84) for GLOBAL_POSITION_INT/HOME_POSITION",
       "HOME"),
    _f("HOME_LON_DEG", 8.545594, -180.0, 180.0, "deg",
       "Home longitude (WGS84) for GLOBAL_POSITION_INT/HOME_POSITION", "HOME"),
    _f("HOME_ALT_M", 488.0, -500.0, 9000.0, "m", "Home altitude above mean sea level", "HOME"),
    # --- Telemetry rates on each GCS link (0 disables; SET_MESSAGE_INTERVAL overrides per link)
    _f("GCS_RATE_STATUS", 2.0, 0.0, _RATE_MAX_HZ, "Hz", "SYS_STATUS and EXTENDED_SYS_STATE rate", "GCS"),
    _f("GCS_RATE_ATT", 50.0, 0.0, _RATE_MAX_HZ, "Hz", "ATTITUDE and ATTITUDE_QUATERNION rate", "GCS"),
    _f("GCS_RATE_POS", 50.0, 0.0, _RATE_MAX_HZ, "Hz", "LOCAL_POSITION_NED and GLOBAL_POSITION_INT rate", "GCS"),
    _f("GCS_RATE_HUD", 4.0, 0.0, _RATE_MAX_HZ, "Hz", "VFR_HUD rate", "GCS"),
    _f("GCS_RATE_ESC", 50.0, 0.0, _RATE_MAX_HZ, "Hz",
       "Per-motor telemetry rate: ESC_TELEMETRY_1_TO_4/5_TO_8 and NAMED_VALUE_FLOAT/INT motor values", "GCS"),
    _f("GCS_RATE_HOME", 0.5, 0.0, _RATE_MAX_HZ, "Hz", "HOME_POSITION rate", "GCS"),
    _f("GCS_RATE_BAT", 1.0, 0.0, _RATE_MAX_HZ, "Hz", "BATTERY_STATUS rate (once the first supply report is in)", "GCS"),
)


