"""Every tunable of the flight software in one registry, collected from the configs that declare them.

Each parameter is declared once, beside the configuration that uses it (``autopilot.params.tunable``):
the MPC's (MPC_*) on ``MpcConfig`` / ``MpcWeights`` / ``ControllerConfig``, eq. (15)'s (RC_*) on
``ReferenceConfig``, the flight phases' (TKO_*, LND_*, MIS_TAKEOFF_ALT) on ``CommanderConfig``, the fault
detector's (FD_*) on ``DetectorConfig``, the ground-station endpoint's (SYS_*, HOME_*, GCS_*) beside the
endpoint. This module puts them in wire order (the MAVLink param_index), builds the parameter store,
and ``bind`` makes a PARAM_SET reach every component that uses the parameter:

- MPC_* and RC_*: the controller is rebuilt from the new values (same LPV families, new QP), at the
  next step; the commander's climb lead follows RC_A16 and RC_TAU too;
- TKO_*, LND_*, MIS_TAKEOFF_ALT: the commander's configuration, from the next step;
- FD_*: the fault detector's configuration (latches and estimates kept);
- BAT_LOW_THR, BAT_CRIT_THR, COM_LOW_BAT_ACT: the battery monitor's levels and action;
- SYS_*, HOME_*, GCS_*: read by the endpoint and the vehicle view at every use.

``component_values(core)`` says which value each component is using now (the test that sets every
parameter in turn checks it). docs/parameters.md is generated from ``all_param_defs()``.
"""

from __future__ import annotations

from collections.abc import Mapping

from autopilot import detector as detector_mod
from autopilot.battery import BatteryConfig
from autopilot.battery import check_params as battery_check_params
from autopilot.commander import CommanderConfig
from autopilot.config import MPC_PARAM_DEFS
from autopilot.control import ControllerContext, make_controller
from autopilot.core import FlightCore
from autopilot.detector import DetectorConfig, FaultDetector
from autopilot.gcs.parameters import ENDPOINT_PARAMS
from autopilot.params import (
    CrossCheck,
    ParamDef,
    ParamStore,
    check_control_horizon,
    config_from_values,
    config_values,
    tunable_defs,
    tunable_names,
)
from autopilot.reference import ReferenceConfig

#: Parameters that the controller uses (a change rebuilds it): the MPC's and eq. (15)'s groups.
CONTROLLER_GROUPS = ("MPC", "RC")


def all_param_defs() -> tuple[ParamDef, ...]:
    """Every parameter, in wire (param_index) order."""
    return (*MPC_PARAM_DEFS, *tunable_defs(ReferenceConfig, "RC"), *ENDPOINT_PARAMS,
            *tunable_defs(CommanderConfig, "TKO"), *detector_mod.PARAMS, *tunable_defs(BatteryConfig, "BAT"))


def all_checks() -> tuple[CrossCheck, ...]:
    """The cross-parameter rules (MPC_NC <= MPC_N; the detector's FD_PROBE_MS < FD_PROBE_S; BAT_CRIT_THR <
    BAT_LOW_THR)."""
    return (check_control_horizon, detector_mod.check_params, battery_check_params)


def default_store() -> ParamStore:
    """A parameter store with every parameter at its default (the paper's Table 4 for the controller)."""
    return ParamStore(all_param_defs(), all_checks())


def commander_config(values: Mapping[str, float]) -> CommanderConfig:
    """The commander's configuration from parameter values: its own tunables, and the climb lead of eq. (15)'s
    vertical gain |RC_A16| and filter RC_TAU (missing names keep the defaults)."""
    ref = ReferenceConfig()
    return config_from_values(CommanderConfig, values,
                              vz_gain_1_s=abs(float(values.get("RC_A16", ref.a16))),
                              reference_tau_s=float(values.get("RC_TAU", ref.tau_s)))


def _group(name: str) -> str:
    return name.split("_", 1)[0]


def bind(core: FlightCore, store: ParamStore, controller_spec: str, context: ControllerContext) -> None:
    """Subscribe ``core``'s components to ``store``: every accepted PARAM_SET takes effect at the next step in
    each component that uses the parameter (module docstring). Refusals never reach here (the store keeps
    the old value)."""
    commander_names = set(tunable_names(CommanderConfig)) | {"RC_A16", "RC_TAU"}
    detector_names = {d.name for d in detector_mod.PARAMS}
    battery_names = set(tunable_names(BatteryConfig))

    def on_param(name: str, value: float) -> None:
        values = store.as_dict()
        if _group(name) in CONTROLLER_GROUPS:
            core.controller = make_controller(controller_spec, context.with_params(values))
        if name in commander_names:
            core.commander_config = commander_config(values)
        if name in detector_names and isinstance(core.status_source, FaultDetector):
            core.status_source.config = DetectorConfig.from_params(values)
        if name in battery_names:
            core.battery.config = config_from_values(BatteryConfig, values)

    store.subscribe(on_param)


def component_values(core: FlightCore) -> dict[str, dict[str, float]]:
    """Component -> {parameter name: the value it uses now}: the controller (if it reports them), the
    commander (its tunables and the RC_A16 / RC_TAU it mirrors), the fault detector (if that is the source)."""
    out: dict[str, dict[str, float]] = {}
    report = getattr(core.controller, "parameter_values", None)
    if callable(report):
        out["controller"] = dict(report())
    cc = core.commander.config
    out["commander"] = {**config_values(cc), "RC_A16": -cc.vz_gain_1_s, "RC_TAU": cc.reference_tau_s}
    if isinstance(core.status_source, FaultDetector):
        out["detector"] = config_values(core.status_source.config)
    out["battery"] = config_values(core.battery.config)
    return out
