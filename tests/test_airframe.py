"""Airframe TOML loading, validation and the derived numbers of DESIGN.md section 4."""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from evtol.airframe import Airframe, AirframeError, load_airframe, parameter_table
from evtol.messages import N_ROTORS

PACKAGED_TOML = resources.files("evtol.data").joinpath("hexa_evtol.toml").read_text()


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "airframe.toml"
    path.write_text(text)
    return path


def _replace_once(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"test fixture: {old!r} must occur once in the packaged TOML"
    return text.replace(old, new)


def _line_of(text: str, key: str) -> str:
    lines = [ln for ln in text.splitlines(keepends=True) if ln.startswith(f"{key} = ")]
    assert len(lines) == 1, key
    return lines[0]


# ---- the packaged file --------------------------------------------------------------------------


def test_packaged_toml_loads_into_a_frozen_airframe():
    af = load_airframe()
    assert isinstance(af, Airframe)
    with pytest.raises(dataclasses.FrozenInstanceError):
        af.body_mass_kg = 1.0  # type: ignore[misc]


def test_packaged_toml_loaded_from_a_path_equals_the_packaged_default(tmp_path):
    assert load_airframe(_write(tmp_path, PACKAGED_TOML)) == load_airframe()


def test_every_toml_entry_has_value_unit_and_source():
    import tomllib

    data = tomllib.loads(PACKAGED_TOML)
    n = 0
    for section in data.values():
        for key, entry in section.items():
            assert set(entry) == {"value", "unit", "source"}, key
            assert entry["source"].strip(), key
            n += 1
    assert n == len(parameter_table())


def test_paper_motor_numbering_and_counter_rotating_central_pairs(airframe):
    r = airframe.rotor_positions_m
    # 1 front-right, 2 front-left, 3 mid-right, 4 mid-left, 5 rear-right, 6 rear-left (FRD: x fwd, y right).
    assert r[0, 0] > 0 and r[0, 1] > 0
    assert r[1, 0] > 0 and r[1, 1] < 0
    assert r[2, 0] == 0 and r[2, 1] > 0
    assert r[3, 0] == 0 and r[3, 1] < 0
    assert r[4, 0] < 0 and r[4, 1] > 0
    assert r[5, 0] < 0 and r[5, 1] < 0
    for a, b in ((0, 5), (1, 4), (2, 3)):  # central-symmetric partners counter-rotate
        np.testing.assert_array_equal(r[a, :2], -r[b, :2])
        assert airframe.spin[a] == -airframe.spin[b]
    np.testing.assert_array_equal(airframe.spin, [1, -1, -1, 1, 1, -1])  # 1 CW seen from above


# ---- refusals: each names the key ------------------------------------------------------------------


def _unknown_key(t: str) -> str:
    return _replace_once(t, "[mass]\n", '[mass]\nwing_span_m = { value = 1.0, unit = "m", source = "x" }\n')


def _unknown_section(t: str) -> str:
    return t + '\n[wing]\nspan_m = { value = 1.0, unit = "m", source = "x" }\n'


def _wrong_section(t: str) -> str:
    line = _line_of(t, "body_mass_kg")
    return _replace_once(t.replace(line, ""), "[inertia]\n", "[inertia]\n" + line)


def _wrong_unit(t: str) -> str:
    return _replace_once(t, 'value = 2240.7276, unit = "kg"', 'value = 2240.7276, unit = "lb"')


def _missing_key(t: str) -> str:
    return t.replace(_line_of(t, "rotor_spin_kg_m2"), "")


def _out_of_range(t: str) -> str:
    return _replace_once(t, "value = 2240.7276", "value = -5.0")


def _nan(t: str) -> str:
    return _replace_once(t, "diameter_m = { value = 3.5,", "diameter_m = { value = nan,")


def _wrong_shape(t: str) -> str:
    return _replace_once(t, "value = [2.0, 3.0, 6.0]", "value = [2.0, 3.0]")


def _ragged_shape(t: str) -> str:
    return _replace_once(t, "[4.5, 2.5, -1.0],   # 1", "[4.5, 2.5],   # 1")


def _not_a_number(t: str) -> str:
    return _replace_once(t, "value = [2.0, 3.0, 6.0]", 'value = [2.0, "three", 6.0]')


def _extra_field(t: str) -> str:
    return _replace_once(t, 'value = 2240.7276, unit = "kg"', 'value = 2240.7276, tol = 1, unit = "kg"')


def _switch_not_binary(t: str) -> str:
    return _replace_once(t, "body_drag = { value = 1,", "body_drag = { value = 0.5,")


def _unbalanced_spin(t: str) -> str:
    return _replace_once(t, "value = [1, -1, -1, 1, 1, -1]", "value = [1, 1, -1, 1, 1, -1]")


@pytest.mark.parametrize(
    ("edit", "must_name"),
    [
        (_unknown_key, "mass.wing_span_m"),
        (_unknown_section, "wing.span_m"),
        (_wrong_section, "inertia.body_mass_kg"),
        (_wrong_unit, "mass.body_mass_kg"),
        (_missing_key, "rotor_spin_kg_m2"),
        (_out_of_range, "body_mass_kg"),
        (_nan, "diameter_m"),
        (_wrong_shape, "drag_area_frd_m2"),
        (_ragged_shape, "position_frd_m"),
        (_not_a_number, "drag_area_frd_m2"),
        (_extra_field, "mass.body_mass_kg"),
        (_switch_not_binary, "body_drag"),
        (_unbalanced_spin, "spin_direction"),
    ],
    ids=lambda v: v.__name__.strip("_") if callable(v) else None,
)
def test_bad_airframe_file_is_refused_with_a_message_naming_the_key(tmp_path, edit, must_name):
    path = _write(tmp_path, edit(PACKAGED_TOML))
    with pytest.raises(AirframeError) as info:
        load_airframe(path)
    msg = str(info.value)
    assert must_name in msg
    assert "\n" not in msg
    assert str(path) in msg  # and the file


def test_wrong_unit_message_says_which_unit_was_expected(tmp_path):
    with pytest.raises(AirframeError, match=r"'lb', expected 'kg'"):
        load_airframe(_write(tmp_path, _wrong_unit(PACKAGED_TOML)))


def test_malformed_toml_is_an_airframe_error(tmp_path):
    with pytest.raises(AirframeError, match="airframe.toml"):
        load_airframe(_write(tmp_path, PACKAGED_TOML + "\n[mass\n"))


def test_replace_validates_the_changed_value(airframe):
    with pytest.raises(AirframeError, match="rotor_spin_kg_m2"):
        airframe.replace(rotor_spin_kg_m2=-1.0)
    heavier = airframe.replace(body_mass_kg=2500.0)
    assert heavier.total_mass_kg == pytest.approx(2500.0 + 6 * 4.5454)


# ---- derived numbers (DESIGN.md section 4) -------------------------------------------------------


def test_total_mass_is_2268_kg(airframe):
    assert airframe.total_mass_kg == pytest.approx(2268.0, abs=1e-9)


def test_hover_speed_is_100_7_rad_s(airframe):
    assert airframe.hover_speed_rad_s == pytest.approx(100.7, rel=1e-12)
    weight_per_rotor_N = airframe.total_mass_kg * airframe.gravity_m_s2 / N_ROTORS
    # m g / 6 = 3706.9 N (DESIGN.md section 4 says 3707.6 N, an arithmetic slip of 0.02%).
    assert weight_per_rotor_N == pytest.approx(3706.91, abs=0.01)


def test_hover_power_is_about_62_kW_and_matches_momentum_theory_at_fm_0_75(airframe):
    assert airframe.hover_power_W == pytest.approx(62.0e3, rel=0.005)
    thrust_N = airframe.total_mass_kg * airframe.gravity_m_s2 / N_ROTORS
    disk_m2 = math.pi * (airframe.diameter_m / 2) ** 2
    ideal_W = thrust_N**1.5 / math.sqrt(2 * airframe.air_density_kg_m3 * disk_m2)
    assert ideal_W == pytest.approx(46.49e3, rel=1e-3)
    assert airframe.hover_power_W == pytest.approx(ideal_W / 0.75, rel=1e-9)


def test_hover_input_is_k_n_h_squared(airframe):
    assert airframe.hover_input_rad_s2 == pytest.approx(87.93, abs=0.01)
    assert airframe.hover_input_rad_s2 == pytest.approx(
        airframe.resistant_coefficient_1_rad * airframe.hover_speed_rad_s**2, rel=1e-15
    )


def test_rotor_diameter_is_a_thin_disk_with_the_paper_spin_inertia(airframe):
    radius_m = math.sqrt(2 * airframe.rotor_spin_kg_m2 / airframe.rotor_mass_kg)
    assert airframe.diameter_m == pytest.approx(2 * radius_m, rel=0.005)


def test_inertia_adds_rotor_masses_and_inertias_when_switched_on(airframe):
    J = airframe.inertia_kg_m2
    np.testing.assert_allclose(J, J.T)
    assert np.all(np.linalg.eigvalsh(J) > 0)
    J_body = airframe.replace(rotor_inertia_in_body=0).inertia_kg_m2
    np.testing.assert_array_equal(J_body, np.diag([9400.0, 12000.0, 20000.0]))
    r = airframe.rotor_positions_m
    m = airframe.rotor_mass_kg
    expected_zz = 20000.0 + N_ROTORS * airframe.rotor_spin_kg_m2 + m * np.sum(r[:, 0] ** 2 + r[:, 1] ** 2)
    assert J[2, 2] == pytest.approx(expected_zz, rel=1e-12)
