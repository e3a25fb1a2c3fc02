"""Tests for ecoacc_codegen.config: defaults, TOML loading, validation, round trip, paths."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import pytest

from ecoacc_codegen.config import (
    SECTIONS,
    Config,
    VehicleConfig,
    config_to_toml,
    describe_keys,
    load_config,
)
from ecoacc_codegen.errors import ConfigError, EcoAccError


def config_error(path: Path) -> str:
    """Load a bad config file and return its one-line error message."""
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert "\n" not in message, f"error message is not one line: {message!r}"
    return message


# --- defaults ---------------------------------------------------------------------------------


def test_defaults_are_the_paper_vehicle_table() -> None:
    vehicle = load_config().vehicle
    assert vehicle.mass_kg == 1600.0
    assert vehicle.drag_coefficient == 0.373
    assert vehicle.frontal_area_m2 == 2.0107
    assert vehicle.air_density_kgpm3 == 1.2
    assert vehicle.rolling_resistance == 0.0088
    assert vehicle.gravity_mps2 == 9.81
    assert vehicle.gear_ratio == 7.4
    assert vehicle.wheel_radius_m == 0.326
    assert vehicle.slope_rad == 0.0


def test_defaults_simulation_and_constraints() -> None:
    config = load_config()
    assert config.simulation.time_step_s == 1.0
    assert config.simulation.initial_gap_m == 50.0
    assert config.simulation.initial_speed_mps == 0.0
    assert config.constraints.gap_max_m == 2000.0
    assert config.constraints.speed_max_mps == 40.0


def test_no_path_gives_the_defaults() -> None:
    config = load_config(None)
    assert config == Config()
    assert config.source == "<defaults>"


def test_describe_keys_covers_every_field() -> None:
    keys = [key for key, _, _ in describe_keys()]
    expected = [
        f"{name}.{fld.name}" for name, cls in SECTIONS.items() for fld in dataclasses.fields(cls)
    ]
    assert keys == expected
    assert "vehicle.mass_kg" in keys
    assert all(doc for _, _, doc in describe_keys())


# --- loading ----------------------------------------------------------------------------------


def test_overrides_load_and_other_keys_keep_defaults(write_file) -> None:
    path = write_file(
        "[vehicle]\nmass_kg = 1500.5\ndrag_coefficient = 0.3\n\n[simulation]\ninitial_gap_m = 30\n"
    )
    config = load_config(path)
    assert config.vehicle.mass_kg == 1500.5
    assert config.vehicle.drag_coefficient == 0.3
    assert config.simulation.initial_gap_m == 30.0
    assert config.source == str(path)
    # untouched keys and sections keep their defaults
    assert config.vehicle.frontal_area_m2 == VehicleConfig().frontal_area_m2
    assert config.simulation.time_step_s == 1.0
    assert config.motor == Config().motor
    assert config.constraints == Config().constraints
    assert config.idm == Config().idm


def test_int_is_accepted_for_a_float_key(write_file) -> None:
    config = load_config(write_file("[vehicle]\nmass_kg = 1700\n"))
    assert config.vehicle.mass_kg == 1700.0
    assert type(config.vehicle.mass_kg) is float


def test_empty_file_gives_the_defaults(write_file) -> None:
    path = write_file("# nothing\n")
    config = load_config(path)
    assert config == Config()
    assert config.source == str(path)


def test_config_equality_ignores_source(write_file) -> None:
    assert load_config(write_file("", "a.toml")) == load_config(write_file("", "b.toml"))


# --- bad files --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "names"),
    [
        pytest.param("[vehicel]\nmass_kg = 1.0\n", "[vehicel]", id="unknown-section"),
        pytest.param("vehicle = 3\n", "'vehicle'", id="section-not-a-table"),
        pytest.param("[vehicle]\nmas_kg = 1600.0\n", "'vehicle.mas_kg'", id="unknown-key"),
        pytest.param('[vehicle]\nmass_kg = "1600"\n', "'vehicle.mass_kg'", id="string-for-float"),
        pytest.param("[vehicle]\nmass_kg = true\n", "'vehicle.mass_kg'", id="bool-for-float"),
        pytest.param(
            "[vehicle]\nmass_kg = { value = 1600.0 }\n", "'vehicle.mass_kg'", id="inline-table"
        ),
        pytest.param("[vehicle.mass_kg]\nvalue = 1600.0\n", "'vehicle.mass_kg'", id="sub-table"),
        pytest.param("[vehicle]\nmass_kg = [1600.0]\n", "'vehicle.mass_kg'", id="array"),
        pytest.param("[motor]\nefficiency_map = 3\n", "'motor.efficiency_map'", id="int-for-str"),
        pytest.param("[vehicle]\nmass_kg = -1600.0\n", "'vehicle.mass_kg'", id="negative-mass"),
        pytest.param("[vehicle]\nmass_kg = 0\n", "'vehicle.mass_kg'", id="zero-mass"),
        pytest.param(
            "[simulation]\ntime_step_s = 0.0\n", "'simulation.time_step_s'", id="zero-time-step"
        ),
        pytest.param(
            "[simulation]\ntime_step_s = -1.0\n",
            "'simulation.time_step_s'",
            id="negative-time-step",
        ),
        pytest.param("[vehicle]\nmass_kg = nan\n", "'vehicle.mass_kg'", id="nan"),
        pytest.param("[vehicle]\nmass_kg = inf\n", "'vehicle.mass_kg'", id="inf"),
        pytest.param(
            "[constraints]\ngap_max_m = -inf\n", "'constraints.gap_max_m'", id="minus-inf"
        ),
        pytest.param(
            "[vehicle]\nrolling_resistance = 1.0\n", "'vehicle.rolling_resistance'", id="fraction"
        ),
        pytest.param("[vehicle]\nslope_rad = 1.0\n", "'vehicle.slope_rad'", id="steep-slope"),
        pytest.param(
            "[simulation]\ninitial_speed_mps = -0.5\n",
            "'simulation.initial_speed_mps'",
            id="negative-speed",
        ),
    ],
)
def test_bad_value_names_file_and_key(write_file, text: str, names: str) -> None:
    path = write_file(text)
    message = config_error(path)
    assert message.startswith(f"{path}: ")
    assert names in message


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ('[vehicle]\nmass_kg = "1600"\n', "must be float, got str"),
        ("[vehicle]\nmass_kg = true\n", "must be float, got bool"),
        ("[vehicle]\nmass_kg = -1600.0\n", "must be > 0"),
        ("[vehicle]\nmass_kg = nan\n", "must be finite"),
        ("[vehicle]\nmass_kg = inf\n", "must be finite"),
        ("[simulation]\ntime_step_s = 0.0\n", "must be > 0"),
    ],
)
def test_bad_value_says_what_is_wrong(write_file, text: str, problem: str) -> None:
    assert problem in config_error(write_file(text))


def test_unknown_key_lists_the_known_keys(write_file) -> None:
    message = config_error(write_file("[vehicle]\nmas_kg = 1600.0\n"))
    assert "unknown key 'vehicle.mas_kg'" in message
    assert "mass_kg" in message.split("known:", 1)[1]


def test_invalid_toml_names_the_file(write_file) -> None:
    path = write_file("[vehicle]\nmass_kg = = 1600\n")
    message = config_error(path)
    assert message.startswith(f"{path}: ")
    assert "not valid TOML" in message
    assert "line 2" in message


def test_duplicate_key_is_invalid_toml(write_file) -> None:
    path = write_file("[vehicle]\nmass_kg = 1.0\nmass_kg = 2.0\n")
    assert config_error(path).startswith(f"{path}: not valid TOML")


def test_missing_file_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere" / "missing.toml"
    message = config_error(path)
    assert message.startswith(f"{path}: ")
    assert "cannot read" in message


def test_directory_instead_of_file(tmp_path: Path) -> None:
    assert config_error(tmp_path).startswith(f"{tmp_path}: cannot read")


def test_non_utf8_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"# \xe9t\xe9\n[vehicle]\nmass_kg = 1600.0\n")
    assert config_error(path).startswith(f"{path}: not UTF-8")


def test_byte_order_mark_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[vehicle]\nmass_kg = 1500.0\n")
    assert load_config(path).vehicle.mass_kg == 1500.0


def test_config_error_is_an_ecoacc_error() -> None:
    assert issubclass(ConfigError, EcoAccError)


# --- round trip -------------------------------------------------------------------------------


def test_defaults_round_trip(write_file) -> None:
    text = config_to_toml(load_config())
    assert load_config(write_file(text)) == Config()


def test_config_to_toml_round_trips(write_file) -> None:
    original = load_config(
        write_file(
            "[vehicle]\nmass_kg = 1234.5\nslope_rad = -0.01\n"
            '[motor]\nefficiency_map = "maps/eff.csv"\n'
            "[constraints]\ntime_gap_s = 1.2\n"
            "[idm]\nexponent = 3\n",
            "in/config.toml",
        )
    )
    text = config_to_toml(original)
    assert f"source: {original.source}" in text.splitlines()[0]
    reloaded = load_config(write_file(text, "out/effective.toml"))
    assert reloaded == original
    assert reloaded.source != original.source


def test_config_to_toml_writes_every_key() -> None:
    parsed = tomllib.loads(config_to_toml(Config()))
    assert set(parsed) == set(SECTIONS)
    for name, cls in SECTIONS.items():
        assert set(parsed[name]) == {f.name for f in dataclasses.fields(cls)}
    assert math.isclose(parsed["vehicle"]["mass_kg"], 1600.0)


# --- data-file paths --------------------------------------------------------------------------


def test_relative_paths_resolve_against_the_config_folder(
    write_file, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = write_file(
        '[motor]\nefficiency_map = "maps/eff.csv"\ntorque_limits = "../limits.csv"\n',
        "project/conf/config.toml",
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    motor = load_config(path).motor
    folder = (tmp_path / "project" / "conf").resolve()
    assert motor.efficiency_map == str(folder / "maps" / "eff.csv")
    assert motor.torque_limits == str((folder / ".." / "limits.csv").resolve())


def test_relative_config_path_resolves_against_its_folder(
    write_file, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    write_file('[motor]\nefficiency_map = "eff.csv"\n', "conf/config.toml")
    monkeypatch.chdir(tmp_path)
    motor = load_config("conf/config.toml").motor
    assert motor.efficiency_map == str((tmp_path / "conf" / "eff.csv").resolve())


def test_builtin_and_absolute_paths_stay(write_file, tmp_path: Path) -> None:
    absolute = str(tmp_path / "abs" / "limits.csv")
    path = write_file(
        f"[motor]\nefficiency_map = 'builtin:other.csv'\ntorque_limits = '{absolute}'\n"
    )
    motor = load_config(path).motor
    assert motor.efficiency_map == "builtin:other.csv"
    assert motor.torque_limits == absolute


def test_default_data_paths_are_builtin() -> None:
    motor = load_config().motor
    assert motor.efficiency_map.startswith("builtin:")
    assert motor.torque_limits.startswith("builtin:")
