"""The typed parameter registry: definitions, validation, float32 storage, cross-checks, docs."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from autopilot import params as params_mod
from autopilot.params import ParamDef, ParamStore, to_float32
from autopilot.tunables import all_param_defs, default_store

DEFAULT_PARAMS = all_param_defs()

REPO = Path(__file__).resolve().parents[1]


def _store() -> ParamStore:
    return default_store()


def test_defaults_are_the_papers_table4() -> None:
    s = _store()
    assert s.get("MPC_N") == 20 and isinstance(s.get("MPC_N"), int)
    assert s.get("MPC_NC") == 4
    assert s.get("MPC_MODE") == 0
    q = [s.get(n) for n in ("MPC_Q_VX", "MPC_Q_VY", "MPC_Q_VZ", "MPC_Q_PITCHRT", "MPC_Q_ROLLRT", "MPC_Q_YAWRT")]
    assert q == [1.0, 1.0, 1000.0**2, 20000.0**2, 20000.0**2, 1000.0**2]
    assert (s.get("MPC_Q_ATT"), s.get("MPC_Q_POS"), s.get("MPC_Q_ROTOR")) == (0.0, 0.0, 0.0)
    assert s.get("MPC_R") == pytest.approx(0.1**2, rel=1e-7)
    gains = {n: s.get(n) for n in ("RC_A16", "RC_A22", "RC_A24", "RC_A31", "RC_A33", "RC_A45")}
    assert gains == pytest.approx({"RC_A16": -0.3, "RC_A22": 0.1, "RC_A24": -1.5, "RC_A31": -0.1,
                                   "RC_A33": -1.5, "RC_A45": -1.0}, rel=1e-7)
    assert s.get("RC_TAU") == pytest.approx(0.2, rel=1e-7)
    assert (s.get("RC_DX_MAX"), s.get("RC_ANG_MAX")) == (5.0, 0.5)
    assert s.get("RC_RATE_MAX") == pytest.approx(0.03, rel=1e-7)
    assert s.get("SYS_FAILURE_EN") == 0
    assert (s.get("HOME_LAT_DEG"), s.get("HOME_LON_DEG")) == pytest.approx((47.397742, 8.545594), abs=1e-5)
    assert s.get("HOME_ALT_M") == 488.0


def test_every_name_fits_mavlink_param_id_and_is_unique() -> None:
    names = [d.name for d in DEFAULT_PARAMS]
    assert len(names) == len(set(names))
    assert all(1 <= len(n) <= 16 and n == n.upper() for n in names)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"name": "THIS_NAME_IS_TOO_LONG"}, "1..16"),
        ({"name": "mpc_lower"}, "must match"),
        ({"kind": "double"}, "kind"),
        ({"default": 11.0}, "outside"),
        ({"min": 5.0, "max": 1.0, "default": 3.0}, "min"),
        ({"default": math.nan}, "finite"),
        ({"kind": "int", "default": 2.5}, "integral"),
        ({"kind": "int", "max": 2**25}, "2\\*\\*24"),
        ({"description": "two\nlines"}, "one non-empty line"),
        ({"description": " "}, "one non-empty line"),
        ({"group": ""}, "group"),
        ({"default": True}, "number"),
    ],
)
def test_paramdef_rejects_bad_definitions(kwargs: dict, match: str) -> None:
    base = dict(name="TEST_P", kind="float", default=1.0, min=0.0, max=10.0, unit="m", description="d", group="G")
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ParamDef(**base)


def test_accepted_set_changes_value_and_notifies_subscribers() -> None:
    s = _store()
    seen: list[tuple[str, float]] = []
    s.subscribe(lambda n, v: seen.append((n, v)))
    r = s.set("MPC_R", 0.02)
    assert r.ok and r.reason == ""
    assert s.get("MPC_R") == to_float32(0.02) == r.value
    assert seen == [("MPC_R", to_float32(0.02))]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_set_refuses_non_finite_and_keeps_old_value(bad: float) -> None:
    s = _store()
    old = s.get("MPC_R")
    r = s.set("MPC_R", bad)
    assert not r.ok and "not finite" in r.reason and r.value == old and s.get("MPC_R") == old


def test_set_refuses_out_of_range_with_the_range_in_the_reason() -> None:
    s = _store()
    r = s.set("MPC_N", 1000)
    assert not r.ok and "[1, 100]" in r.reason and s.get("MPC_N") == 20
    r = s.set("MPC_R", 0.0)  # R must be positive definite
    assert not r.ok and s.get("MPC_R") == pytest.approx(0.01, rel=1e-7)


def test_set_refuses_non_integral_value_for_int_parameter() -> None:
    s = _store()
    r = s.set("MPC_N", 20.5)
    assert not r.ok and "not an integer" in r.reason and s.get("MPC_N") == 20
    assert s.set("MPC_N", 30.0).ok and s.get("MPC_N") == 30 and isinstance(s.get("MPC_N"), int)


def test_set_refuses_unknown_name_and_non_numbers() -> None:
    s = _store()
    r = s.set("NOPE", 1.0)
    assert not r.ok and math.isnan(r.value) and "unknown" in r.reason
    assert not s.set("MPC_N", "20").ok
    assert not s.set("SYS_FAILURE_EN", True).ok


def test_control_horizon_must_not_exceed_prediction_horizon() -> None:
    s = _store()
    r = s.set("MPC_NC", 30)
    assert not r.ok and "MPC_NC (30) must be <= MPC_N (20)" in r.reason and s.get("MPC_NC") == 4
    assert not s.set("MPC_N", 3).ok and s.get("MPC_N") == 20
    assert s.set("MPC_N", 50).ok and s.set("MPC_NC", 30).ok


def test_values_are_held_as_float32_so_a_wire_round_trip_is_a_no_op() -> None:
    s = _store()
    for name in ("RC_A22", "MPC_R", "HOME_LAT_DEG", "RC_TAU"):
        v = s.get(name)
        assert to_float32(v) == v
        assert s.set(name, v).ok and s.get(name) == v


def test_values_equal_to_a_bound_stay_accepted_after_float32_rounding() -> None:
    s = _store()
    assert s.set("RC_RATE_MAX", 1.0).ok
    assert s.set("SYS_FAIL_PWR", 1.0).ok and s.set("SYS_FAIL_PWR", 0.0).ok
    assert s.set("HOME_LAT_DEG", 90.0).ok and s.set("HOME_LAT_DEG", -90.0).ok
    assert s.set("MPC_R", 1e-6).ok  # 1e-6 is not a float32; its rounding equals the rounded bound


def test_index_and_by_index_agree_with_names() -> None:
    s = _store()
    assert s.count == len(DEFAULT_PARAMS) == len(s.names())
    for i, name in enumerate(s.names()):
        assert s.index(name) == i and s.by_index(i).name == name
    with pytest.raises(IndexError):
        s.by_index(s.count)
    with pytest.raises(IndexError):
        s.by_index(-1)
    with pytest.raises(KeyError):
        s.index("NOPE")
    assert set(s.as_dict()) == set(s.names())


def test_subscriber_exception_is_counted_and_the_set_stands() -> None:
    s = _store()

    def boom(name: str, value: float) -> None:
        raise RuntimeError("subscriber bug")

    s.subscribe(boom)
    assert s.set("MPC_N", 25).ok and s.get("MPC_N") == 25 and s.callback_errors == 1


def test_store_rejects_duplicate_names_and_defaults_violating_a_cross_check() -> None:
    d = ParamDef("X_A", "float", 1.0, 0.0, 2.0, "", "d", "G")
    with pytest.raises(ValueError, match="duplicate"):
        ParamStore([d, d])
    with pytest.raises(ValueError, match="cross-check"):
        ParamStore([ParamDef("MPC_N", "int", 2, 1, 10, "", "d", "G"),
                    ParamDef("MPC_NC", "int", 5, 1, 10, "", "d", "G")])


def test_extra_definitions_append_after_the_defaults() -> None:
    fd = ParamDef("XX_LATENCY_MS", "float", 50.0, 1.0, 1000.0, "ms", "a user's parameter", "XX")
    s = ParamStore((*DEFAULT_PARAMS, fd))
    assert s.index("XX_LATENCY_MS") == len(DEFAULT_PARAMS) and s.get("XX_LATENCY_MS") == 50.0


def test_markdown_lists_every_parameter() -> None:
    text = params_mod.markdown_table()
    for d in DEFAULT_PARAMS:
        assert f"`{d.name}`" in text
    assert "Cross-parameter checks: MPC_NC" in text and "FD_" in text


def test_docs_parameters_md_is_the_generated_table() -> None:
    doc = REPO / "docs" / "parameters.md"
    hint = "regenerate: python -m autopilot.params --markdown > docs/parameters.md"
    assert doc.read_text() == params_mod.markdown_table(), hint


def test_cli_prints_markdown(capsys: pytest.CaptureFixture[str]) -> None:
    assert params_mod.main(["--markdown"]) == 0
    assert capsys.readouterr().out == params_mod.markdown_table()
