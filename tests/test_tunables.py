"""Every tunable declared once and live everywhere: a PARAM_SET of any parameter reaches each component that
uses it (autopilot.tunables.bind), the declarations are the store, the presets and docs/parameters.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import tunables
from autopilot.config import controller_config, load_preset
from autopilot.control import ControllerContext, make_controller
from autopilot.controller import ControllerConfig
from autopilot.core import FlightCore
from autopilot.detector import DetectorConfig, FaultDetector
from autopilot.gcs.parameters import ENDPOINT_PARAMS
from autopilot.params import to_float32
from evtol.lpv import build_all_families


@pytest.fixture(scope="module")
def families(airframe):
    return build_all_families(airframe)


def _stack(airframe, families, spec: str = "ampc"):
    """The autopilot process's wiring (autopilot/__main__.py) without the links: store, core, binding."""
    store = tunables.default_store()
    context = ControllerContext(airframe, store.as_dict(), _families=families)
    core = FlightCore(airframe, make_controller(spec, context), FaultDetector(airframe),
                      tunables.commander_config(store.as_dict()))
    tunables.bind(core, store, spec, context)
    return store, core


def _new_value(d, current: float) -> float:
    """A valid value other than ``current`` for parameter ``d`` (inside its range, integral if int)."""
    if d.is_int:
        return current + 1 if current + 1 <= d.max else current - 1
    for v in (current * 1.5 if current else 0.5 * (d.min + d.max), current * 0.5, 0.5 * (d.min + current),
              0.5 * (current + d.max)):
        if d.min <= v <= d.max and to_float32(v) != to_float32(current):
            return v
    raise AssertionError(f"no other valid value for {d.name}")


def test_every_parameter_set_in_turn_reaches_every_component_that_uses_it(airframe, families):
    store, core = _stack(airframe, families)
    endpoint_names = {d.name for d in ENDPOINT_PARAMS}
    used_by_core = set()
    for d in store.definitions():
        new = _new_value(d, store.get(d.name))
        if d.name == "MPC_NC":
            new = 2  # keep MPC_NC <= MPC_N whatever MPC_N is now
        if d.name == "FD_PROBE_MS":
            new = 40.0  # keep FD_PROBE_MS < FD_PROBE_S
        before = core.controller
        res = store.set(d.name, new)
        assert res.ok, res.reason
        seen = tunables.component_values(core)
        users = [c for c, vals in seen.items() if d.name in vals]
        for c in users:
            assert seen[c][d.name] == pytest.approx(store.get(d.name), rel=0, abs=0), (d.name, c)
        if users:
            used_by_core.add(d.name)
        if d.name.startswith(("MPC_", "RC_")):
            assert core.controller is not before, d.name  # rebuilt with the new value
        assert store.callback_errors == 0, d.name
    # Every parameter has a user: the core's components, or the endpoint (read live at every use).
    assert used_by_core | endpoint_names == set(store.names())
    assert not (used_by_core & endpoint_names) or used_by_core & endpoint_names == {"MIS_TAKEOFF_ALT"}


def test_rc_a16_and_takeoff_speed_set_over_mavlink_reach_the_controller_and_the_commander(airframe, families):
    store, core = _stack(airframe, families)
    assert store.set("RC_A16", -0.6).ok and store.set("TKO_SPEED_M_S", 2.0).ok
    assert core.controller.config.reference.a16 == pytest.approx(-0.6, rel=1e-7)
    assert core.commander.config.vz_gain_1_s == pytest.approx(0.6, rel=1e-7)  # the climb lead follows eq. (15)
    assert core.commander.config.takeoff_speed_m_s == 2.0
    assert core.commander_config.takeoff_speed_m_s == 2.0  # and a new simulation's commander gets it too
    core.reset()
    assert core.commander.config.takeoff_speed_m_s == 2.0


def test_a_refused_set_changes_nothing_in_any_component(airframe, families):
    store, core = _stack(airframe, families)
    ctl, cfg = core.controller, core.commander.config
    for name, bad in (("RC_A16", math.nan), ("TKO_SPEED_M_S", 50.0), ("MPC_NC", 50), ("FD_PROBE_MS", 5000.0)):
        assert not store.set(name, bad).ok
    assert core.controller is ctl and core.commander.config is cfg
    assert core.status_source.config == DetectorConfig()


def test_fd_parameters_reach_the_detector_keeping_its_latches(airframe, families):
    store, core = _stack(airframe, families)
    det = core.status_source
    assert store.set("FD_DEBOUNCE_MS", 8).ok and store.set("FD_EN", 0).ok
    assert det.config.debounce_ms == 8 and det.config.enabled is False and core.status_source is det


def test_the_paper_preset_is_the_declared_defaults_and_calibrated_differs_only_where_it_says():
    assert load_preset("paper") == {}
    assert controller_config(load_preset("paper")) == ControllerConfig()
    cal = load_preset("calibrated")
    assert set(cal) == {"MPC_Q_PITCHRT", "MPC_Q_ROLLRT"}
    q = controller_config(cal).mpc.q_diag
    assert q[3] == q[4] == 1.2e6 and q[:3] == ControllerConfig().mpc.q_diag[:3]


def test_defaults_in_the_store_are_the_configs_defaults(airframe, families):
    """Table 4 written once: the store's defaults, read back from each component, are the configs' own."""
    store, core = _stack(airframe, families)
    seen = tunables.component_values(core)
    for vals in seen.values():
        for name, v in vals.items():
            assert to_float32(v) == store.get(name), name
    assert np.isclose(store.get("MPC_R"), 0.01) and store.get("MPC_N") == 20
