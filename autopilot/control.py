"""The controller seam: what every hover controller receives each step and what it returns.

Every controller the project ships (the adaptive LPV-MPC ``ampc``, the conventional MPC ``mpc``, the
gain-scheduled LQR baseline ``lqr``) and any class of yours implements ``Controller``, and every entry
point selects one the same way (``--controller NAME`` or ``--controller package.module:Class`` or
``--controller path/to/file.py:Class``): ``python -m sitl.run``, ``python -m sitl.campaign`` and
``python -m autopilot``. docs/controllers.md is the guide; examples/my_controller.py is a worked example
that the tests fly in process and over the two processes.

The interface (RotorPy's controller template, with the paper's quantities)::

    class MyController:
        def __init__(self, context: ControllerContext) -> None: ...
        def update(self, t_s: float, x: np.ndarray, status: FailureStatus, u_max: np.ndarray) -> ControlOutput
        def reset(self) -> None
        def set_hold(self, hold: HoldPoint) -> None

``update`` is called once per 1 ms step while the vehicle flies (the commander flies the ground phases
itself), with
    t_s      simulated time, s
    x        (18,) the measured state in the paper's Table 3 order (evtol.frames: x1..x3 body speeds
             Vx lateral, Vy longitudinal, Vz up, m/s; x4..x6 pitch, roll, minus yaw rate, rad/s; x7..x9
             roll, pitch, minus yaw, rad; x10..x12 east, north, up, m; x13..x18 rotor speeds, rad/s)
    status   ``FailureStatus``: the failed motor (1..6 or None) and its remaining power fraction r,
             as the fault detector publishes it (or the scenario, under the paper's known-failure mode)
    u_max    (6,) the time-varying input limits of eq. (14) for this status at these rotor speeds, rad/s^2
and returns a ``ControlOutput`` whose ``u`` (6,) are the six propeller-acceleration commands, rad/s^2.
The flight core sends them clipped to [0, u_max] (NaN and inf as 0), so the vehicle never receives
anything else, whatever a controller returns; a controller that plans within the limits is unaffected.
``set_hold`` gives the point to hold (x10..x12 and x9: east, north, up, yaw); the commander moves it
during takeoff and landing, before ``update``. ``reset`` forgets the controller's internal state
(plans, filters); the core calls it when the controller takes over from the ground phases.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from evtol.airframe import Airframe
from evtol.messages import STEP_S, FailureStatus


class HoldPoint(NamedTuple):
    """The point to hold: Table 3 x10, x11, x12 (east, north, up, m) and x9 (yaw, rad)."""

    east_m: float
    north_m: float
    up_m: float
    yaw_rad: float


@dataclass(frozen=True)
class ControlOutput:
    """One control step's result. ``u`` (6,) rad/s^2 is required; the rest are diagnostics.

    u_max (6,)    the limits the controller respected (None: the ones it was given)
    u0 (6,)       the trim input it linearised about, if any
    rho           its scheduling parameter (eq. 3), NaN if it has none
    dx_ref (18,)  its references (eq. 15 fills x3..x6), None if it has none
    solved        a QP (or other optimisation) was solved on this step
    solve_failed  a solve was attempted and failed (the core counts these)
    fallback      ``u`` is a safe fallback, not the controller's plan (the core counts these)
    qp_status     a short status word ("plan", "ACTIVE_SET_KKT", "PIQP_SOLVED", ...)
    """

    u: np.ndarray
    u_max: np.ndarray | None = None
    u0: np.ndarray | None = None
    rho: float = math.nan
    rho_clamped: bool = False
    dx_ref: np.ndarray | None = None
    solved: bool = False
    fallback: bool = False
    qp_status: str = ""
    solve_failed: bool = False


@runtime_checkable
class Controller(Protocol):
    """A hover controller (see the module docstring for the contract)."""

    def update(self, t_s: float, x: np.ndarray, status: FailureStatus, u_max: np.ndarray) -> ControlOutput: ...

    def reset(self) -> None: ...

    def set_hold(self, hold: HoldPoint) -> None: ...


@dataclass
class ControllerContext:
    """What a controller is built from: the autopilot's own airframe copy, the parameter values (name ->
    value, docs/parameters.md), the step, and the LPV families (eq. 2-4) built once and shared."""

    airframe: Airframe
    params: Mapping[str, float] = field(default_factory=dict)
    step_s: float = STEP_S
    _families: dict | None = field(default=None, repr=False)

    @property
    def families(self) -> dict:
        """Motor (1..6) -> LPVFamily of the airframe at the step (built on first use, then shared)."""
        if self._families is None:
            from evtol.lpv import build_all_families

            self._families = build_all_families(self.airframe, self.step_s)
        return self._families

    def with_params(self, params: Mapping[str, float]) -> ControllerContext:
        """The same airframe and families with other parameter values (a parameter changed in flight)."""
        return ControllerContext(self.airframe, dict(params), self.step_s, self._families)


ControllerFactory = Callable[[ControllerContext], Controller]


class ControllerSpecError(ValueError):
    """A controller name or class path that cannot be loaded; the message says why and what is valid."""


def _hover_mpc(ctx: ControllerContext) -> Controller:
    from autopilot.config import controller_config
    from autopilot.controller import HoverController

    return HoverController(ctx.airframe, controller_config(ctx.params), ctx.families)


def _lqr(ctx: ControllerContext) -> Controller:
    from autopilot.lqr import LqrController

    return LqrController(ctx)


#: The controllers the project ships, by name.
BUILTIN: dict[str, ControllerFactory] = {"ampc": _hover_mpc, "mpc": _hover_mpc, "lqr": _lqr}
#: Parameter values a shipped name stands for, set in the parameter store when the controller is chosen (so a
#: later PARAM_SET of MPC_MODE still switches between the adaptive and the conventional MPC in flight).
IMPLIED_PARAMS: dict[str, dict[str, float]] = {"ampc": {"MPC_MODE": 0.0}, "mpc": {"MPC_MODE": 1.0}}
BUILTIN_HELP = {
    "ampc": "adaptive LPV-MPC (the paper's, eq. 3-15)",
    "mpc": "conventional MPC, model fixed at rho = 1 (Fig. 9)",
    "lqr": "gain-scheduled LQR at the failure trim, same limits and clipping (baseline)",
}
CONTROLLER_HELP = ("controller: " + ", ".join(f"{k} ({v})" for k, v in BUILTIN_HELP.items())
                   + "; or your own class as package.module:Class or path/to/file.py:Class")


def _load_class(spec: str) -> type:
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name.isidentifier():
        raise ControllerSpecError(f"unknown controller {spec!r}; valid: {', '.join(BUILTIN)}, "
                                  "package.module:Class or path/to/file.py:Class")
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_file():
            raise ControllerSpecError(f"controller {spec!r}: no file {target}")
        mod_name = f"_user_controller_{abs(hash(str(path.resolve())))}"
        module = sys.modules.get(mod_name)
        if module is None:
            mspec = importlib.util.spec_from_file_location(mod_name, path)
            assert mspec is not None and mspec.loader is not None
            module = importlib.util.module_from_spec(mspec)
            sys.modules[mod_name] = module
            try:
                mspec.loader.exec_module(module)
            except Exception as exc:
                del sys.modules[mod_name]
                raise ControllerSpecError(f"controller {spec!r}: importing {target} failed: {exc!r}") from None
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise ControllerSpecError(f"controller {spec!r}: cannot import {target}: {exc}") from None
    cls = getattr(module, name, None)
    if cls is None:
        raise ControllerSpecError(f"controller {spec!r}: {target} has no {name}")
    for method in ("update", "reset", "set_hold"):
        if not callable(getattr(cls, method, None)):
            raise ControllerSpecError(f"controller {spec!r}: {name} has no {method}() (see autopilot/control.py)")
    return cls


def controller_factory(spec: str) -> ControllerFactory:
    """The factory for a controller spec: a shipped name (``BUILTIN``) or a user class path (checked now)."""
    if spec in BUILTIN:
        return BUILTIN[spec]
    cls = _load_class(spec)
    return lambda ctx: cls(ctx)


def check_controller_spec(spec: str) -> str:
    """``spec`` if it names a loadable controller, else ControllerSpecError (for argparse types and CLIs)."""
    controller_factory(spec)
    return spec


def implied_params(spec: str) -> dict[str, float]:
    """The parameter values that choosing ``spec`` sets (``IMPLIED_PARAMS``; none for user classes)."""
    return dict(IMPLIED_PARAMS.get(spec, {}))


def make_controller(spec: str, context: ControllerContext) -> Controller:
    """Build the controller named by ``spec`` (see ``controller_factory``) from ``context``."""
    ctl = controller_factory(spec)(context)
    if not isinstance(ctl, Controller):
        raise ControllerSpecError(f"controller {spec!r} built a {type(ctl).__name__} without update/reset/set_hold")
    return ctl
