"""Controller configuration from named parameters (the MAVLink parameter names) and presets.

Presets live in autopilot/presets/NAME.toml as a [params] table of parameter name -> value:
``paper`` is Table 4 exactly, ``calibrated`` is our calibration (see the file's header).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from importlib import resources

from autopilot.controller import ControllerConfig
from autopilot.mpc import MpcConfig
from autopilot.reference import ReferenceConfig

#: Parameter names -> index in the Table 3 Q diagonal they set.
Q_PARAMS = {
    "MPC_Q_VX": (0,),
    "MPC_Q_VY": (1,),
    "MPC_Q_VZ": (2,),
    "MPC_Q_PITCHRT": (3,),
    "MPC_Q_ROLLRT": (4,),
    "MPC_Q_YAWRT": (5,),
    "MPC_Q_ATT": (6, 7, 8),
    "MPC_Q_POS": (9, 10, 11),
    "MPC_Q_ROTOR": (12, 13, 14, 15, 16, 17),
}
RC_PARAMS = {
    "RC_A16": "a16",
    "RC_A22": "a22",
    "RC_A24": "a24",
    "RC_A31": "a31",
    "RC_A33": "a33",
    "RC_A45": "a45",
    "RC_TAU": "tau_s",
    "RC_DX_MAX": "dx_speed_max_m_s",
    "RC_ANG_MAX": "dx_angle_max_rad",
    "RC_RATE_MAX": "rate_ref_max_rad_s",
}
SOLVERS = {0: "piqp", 1: "active_set"}


class PresetError(ValueError):
    """Unknown preset or a preset naming unknown parameters."""


def preset_names() -> list[str]:
    return sorted(f.name[:-5] for f in resources.files("autopilot.presets").iterdir() if f.name.endswith(".toml"))


def load_preset(name: str) -> dict[str, float]:
    """Parameter values of a packaged preset."""
    names = preset_names()
    if name not in names:
        raise PresetError(f"unknown preset {name!r}; valid: {', '.join(names)}")
    data = tomllib.loads(resources.files("autopilot.presets").joinpath(f"{name}.toml").read_text())
    params = data.get("params", {})
    known = set(Q_PARAMS) | set(RC_PARAMS) | {"MPC_N", "MPC_NC", "MPC_R", "MPC_MODE", "MPC_SOLVER", "MPC_RHO_TOL"}
    unknown = set(params) - known
    if unknown:
        raise PresetError(f"preset {name}: unknown parameters {sorted(unknown)}")
    return {k: float(v) for k, v in params.items()}


def controller_config(values: Mapping[str, float], *, dt_s: float = 1e-3) -> ControllerConfig:
    """ControllerConfig from parameter values; missing names keep the dataclass defaults (Table 4).

    MPC_MODE: 0 adaptive LPV-MPC, 1 conventional (model fixed at rho = 1).
    MPC_SOLVER: 0 PIQP for every QP, 1 KKT-checked active-set fast path with PIQP fallback.
    """
    base = MpcConfig()
    q = list(base.q_diag)
    for name, idx in Q_PARAMS.items():
        if name in values:
            for i in idx:
                q[i] = float(values[name])
    r = (float(values["MPC_R"]),) * 6 if "MPC_R" in values else base.r_diag
    mpc = MpcConfig(
        q_diag=tuple(q),
        r_diag=r,
        horizon=int(values.get("MPC_N", base.horizon)),
        control_horizon=int(values.get("MPC_NC", base.control_horizon)),
        dt_s=dt_s,
        adaptive=int(values.get("MPC_MODE", 0)) == 0,
        solver=SOLVERS[int(values.get("MPC_SOLVER", 1))],
    )
    rc_kwargs = {field: float(values[name]) for name, field in RC_PARAMS.items() if name in values}
    tol = float(values.get("MPC_RHO_TOL", ControllerConfig.rho_rebuild_tol))
    return ControllerConfig(mpc=mpc, reference=ReferenceConfig(**rc_kwargs), rho_rebuild_tol=tol)
