"""The hover controller's configuration from parameter values (the MAVLink names), and presets.

Each parameter is declared once, on the configuration that uses it (``MpcConfig``, ``MpcWeights``,
``ControllerConfig``, ``ReferenceConfig``); this module only composes them. Presets live in
autopilot/presets/NAME.toml as a [params] table of parameter name -> value, holding only what differs from
the declared defaults: ``paper`` is Table 4 as published (the defaults, so it sets nothing),
``calibrated`` is our calibration (see the file's header).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from importlib import resources

from autopilot.controller import ControllerConfig
from autopilot.mpc import MpcConfig, MpcWeights
from autopilot.params import ParamDef, config_from_values, config_values, tunable_defs, tunable_names
from autopilot.reference import ReferenceConfig

#: The MPC group's parameters (MPC_*), in wire order: horizons, mode and solver; Table 4's weights; the
#: rebuild tolerance.
MPC_PARAM_DEFS: tuple[ParamDef, ...] = (*tunable_defs(MpcConfig, "MPC"), *tunable_defs(MpcWeights, "MPC"),
                                        *tunable_defs(ControllerConfig, "MPC"))
#: Every parameter a preset may set.
PRESET_PARAMS = frozenset((*tunable_names(MpcConfig), *tunable_names(MpcWeights), *tunable_names(ControllerConfig),
                           *tunable_names(ReferenceConfig)))


class PresetError(ValueError):
    """Unknown preset or a preset naming unknown parameters."""


def preset_names() -> list[str]:
    return sorted(f.name[:-5] for f in resources.files("autopilot.presets").iterdir() if f.name.endswith(".toml"))


def load_preset(name: str) -> dict[str, float]:
    """Parameter values of a packaged preset (only what it changes from the declared defaults)."""
    names = preset_names()
    if name not in names:
        raise PresetError(f"unknown preset {name!r}; valid: {', '.join(names)}")
    data = tomllib.loads(resources.files("autopilot.presets").joinpath(f"{name}.toml").read_text())
    params = data.get("params", {})
    unknown = set(params) - PRESET_PARAMS
    if unknown:
        raise PresetError(f"preset {name}: unknown parameters {sorted(unknown)}")
    return {k: float(v) for k, v in params.items()}


def controller_config(values: Mapping[str, float]) -> ControllerConfig:
    """ControllerConfig from parameter values; missing names keep the declared defaults (Table 4).

    MPC_MODE: 0 adaptive LPV-MPC, 1 conventional (model fixed at rho = 1).
    MPC_SOLVER: 0 PIQP for every QP, 1 KKT-checked active-set fast path with PIQP fallback.
    """
    w = config_from_values(MpcWeights, values)
    mpc = config_from_values(MpcConfig, values, q_diag=w.q_diag, r_diag=w.r_diag)
    return config_from_values(ControllerConfig, values, mpc=mpc,
                              reference=config_from_values(ReferenceConfig, values))


def controller_values(config: ControllerConfig) -> dict[str, float]:
    """The parameter values a ControllerConfig carries (the inverse of ``controller_config``)."""
    w = MpcWeights.from_diagonals(config.mpc.q_diag, config.mpc.r_diag)
    return {**config_values(config.mpc), **config_values(w), **config_values(config),
            **config_values(config.reference)}
