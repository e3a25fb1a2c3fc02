"""Tests for ecoacc_codegen.cycles: built-in cycles, user CSVs, resampling."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from ecoacc_codegen.config import load_config
from ecoacc_codegen.cycles import (
    BUILTIN_CYCLES,
    CHECK_CYCLES,
    EVALUATION_CYCLES,
    VALIDATION_CYCLES,
    DriveCycle,
    cycle_spec,
    list_cycles,
    load_cycle,
    load_cycle_csv,
)
from ecoacc_codegen.errors import ConfigError, EcoAccError, InputDataError
from ecoacc_codegen.stop_and_go import stop_and_go_speeds

BUILTIN_FACTS = {
    # name: (duration_s, trapezoidal distance_m)
    "hwfet": (765.0, 16506.8),
    "us06": (600.0, 12887.6),
    "wltc3b": (1800.0, 23266.3),
    "udds": (1369.0, 11990.4),
    "nedc": (1179.0, 11022.2),
    "stopgo": (900.0, 4623.2),
    "tsdc42648": (300.0, 3414.8),
}


def write_csv(tmp_path: Path, text: str, name: str = "cycle.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_error(path: os.PathLike[str] | str) -> str:
    """Load a bad CSV and return the one-line error message."""
    with pytest.raises(InputDataError) as info:
        load_cycle_csv(path)
    message = str(info.value)
    assert "\n" not in message and "\r" not in message
    return message


def assert_at(message: str, path: Path, line: int | None, word: str) -> None:
    """The message names the file, the line (or no line) and the problem."""
    where = f"{path}: " if line is None else f"{path}:{line}: "
    assert message.startswith(where), message
    if line is None:
        assert not re.match(re.escape(str(path)) + r":\d+:", message), message
    assert word.lower() in message.lower(), message


# --- built-in cycles -----------------------------------------------------------------------


def test_list_cycles() -> None:
    assert list_cycles() == sorted(BUILTIN_FACTS)
    assert set(BUILTIN_CYCLES) == set(BUILTIN_FACTS)
    assert BUILTIN_CYCLES["wltc3b"] == "wltc_class3b.csv"


def test_cycle_roles_are_disjoint() -> None:
    roles = (EVALUATION_CYCLES, VALIDATION_CYCLES, CHECK_CYCLES)
    assert sorted(sum(roles, ())) == list_cycles()
    assert len(set(sum(roles, ()))) == sum(len(r) for r in roles)


def test_shipped_stop_and_go_is_the_generator_s() -> None:
    assert np.array_equal(load_cycle("stopgo").speed_mps, stop_and_go_speeds())
    other = stop_and_go_speeds(seed=1)
    assert other[0] == other[-1] == 0.0 and not np.array_equal(other, stop_and_go_speeds())


@pytest.mark.parametrize("bad", ["hwfet", "us06,udds"])
def test_validation_cycles_refuse_an_evaluation_cycle(tmp_path: Path, bad: str) -> None:
    names = ", ".join(f'"{n}"' for n in bad.split(","))
    path = write_csv(tmp_path, f"[validation]\ncycles = [{names}]\n", "bad.toml")
    with pytest.raises(ConfigError, match="evaluation cycle"):
        load_config(path)


def test_validation_cycles_refuse_a_training_cycle(tmp_path: Path) -> None:
    path = write_csv(tmp_path, '[rl]\ntrain_cycles = ["udds"]\n', "bad.toml")
    with pytest.raises(ConfigError, match=r"training cycle of 'rl\.train_cycles'"):
        load_config(path)


@pytest.mark.parametrize("name", sorted(BUILTIN_FACTS))
def test_builtin_cycles_load(name: str) -> None:
    duration, distance = BUILTIN_FACTS[name]
    cycle = load_cycle(name)
    assert cycle.name == name
    assert cycle.source == f"builtin:{name}"
    assert cycle.time_s.dtype == np.float64 and cycle.speed_mps.dtype == np.float64
    assert cycle.time_s[0] == 0.0
    assert cycle.duration_s == pytest.approx(duration)
    assert cycle.distance_m == pytest.approx(distance, abs=0.5)
    assert np.all(cycle.speed_mps >= 0)
    assert np.all(np.diff(cycle.time_s) > 0)


@pytest.mark.parametrize("spelling", ["HWFET", "Hwfet", "hwfet", " hwFET "])
def test_builtin_name_is_case_insensitive(spelling: str) -> None:
    cycle = load_cycle(spelling)
    assert cycle.name == "hwfet"
    assert cycle.duration_s == pytest.approx(765.0)


def test_builtin_arrays_are_read_only() -> None:
    cycle = load_cycle("us06")
    with pytest.raises(ValueError):
        cycle.speed_mps[0] = 1.0


def test_unknown_cycle_name() -> None:
    with pytest.raises(InputDataError) as info:
        load_cycle("foo")
    assert str(info.value) == (
        "unknown cycle 'foo': not a built-in (hwfet, nedc, stopgo, tsdc42648, udds, us06, "
        "wltc3b) and no such file"
    )
    assert isinstance(info.value, EcoAccError)


# --- user CSVs that load -------------------------------------------------------------------


def test_user_csv_loads_via_load_cycle(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n0,0\n1,2\n3,2\n", name="my_trip.csv")
    for arg in (path, str(path)):
        cycle = load_cycle(arg)
        assert cycle.name == "my_trip"
        assert cycle.source == str(path.resolve())
        assert Path(cycle.source).is_absolute()
        np.testing.assert_array_equal(cycle.time_s, [0.0, 1.0, 3.0])
        np.testing.assert_array_equal(cycle.speed_mps, [0.0, 2.0, 2.0])
        assert cycle.distance_m == pytest.approx(1.0 + 4.0)


def test_user_csv_with_extra_and_reordered_columns(tmp_path: Path) -> None:
    text = " grade , speed_mps ,note,  time_s\n0.1, 1.5 ,a, 10\n\n0.2,2.5,b,11\n0.0,0.0,c,12.5\n"
    cycle = load_cycle_csv(write_csv(tmp_path, text))
    np.testing.assert_array_equal(cycle.time_s, [10.0, 11.0, 12.5])
    np.testing.assert_array_equal(cycle.speed_mps, [1.5, 2.5, 0.0])
    assert cycle.duration_s == pytest.approx(2.5)


def test_user_csv_with_bom_and_crlf(tmp_path: Path) -> None:
    path = tmp_path / "windows.csv"
    path.write_bytes(b"\xef\xbb\xbftime_s,speed_mps\r\n0,1\r\n1,1\r\n")
    cycle = load_cycle_csv(path)
    assert cycle.distance_m == pytest.approx(1.0)


# --- user CSVs that fail -------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.csv"
    assert_at(load_error(path), path, None, "no such file")


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    path = tmp_path / "adir"
    path.mkdir()
    assert_at(load_error(path), path, None, "directory")


@pytest.mark.parametrize(
    ("exc", "word"),
    [(PermissionError(13, "Permission denied"), "permission denied"), (OSError(5, "I/O"), "I/O")],
)
def test_unreadable_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, exc: OSError, word: str
) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n0,0\n1,1\n")

    def refuse(*_args: object, **_kwargs: object) -> str:
        raise exc

    monkeypatch.setattr(Path, "read_text", refuse)
    message = load_error(path)
    assert_at(message, path, None, "cannot read")
    assert word.lower() in message.lower()


def test_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "binary.csv"
    path.write_bytes(b"time_s,speed_mps\n\xff\xfe\x00\n")
    assert_at(load_error(path), path, None, "UTF-8")


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_empty_file(tmp_path: Path, text: str) -> None:
    path = write_csv(tmp_path, text)
    assert_at(load_error(path), path, None, "empty")


def test_header_but_no_data_rows(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n\n")
    assert_at(load_error(path), path, None, "no data rows")


def test_single_data_row(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n0,1\n")
    message = load_error(path)
    assert_at(message, path, 2, "at least 2")


def test_missing_one_column(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_kph\n0,0\n1,1\n")
    message = load_error(path)
    assert_at(message, path, 1, "missing column")
    assert "'speed_mps'" in message
    assert "'time_s', 'speed_kph'" in message  # what the header has
    assert "'time_s';" not in message  # time_s is present, so not reported missing


def test_missing_both_columns(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "t,v\n0,0\n1,1\n")
    message = load_error(path)
    assert_at(message, path, 1, "missing columns")
    assert "'time_s', 'speed_mps'" in message
    assert "'t', 'v'" in message


def test_duplicate_column(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps,time_s\n0,0,0\n1,1,1\n")
    assert_at(load_error(path), path, 1, "more than once")


@pytest.mark.parametrize(("row", "found"), [("2,3,4", 3), ("2", 1)])
def test_wrong_number_of_fields(tmp_path: Path, row: str, found: int) -> None:
    path = write_csv(tmp_path, f"time_s,speed_mps\n0,0\n1,1\n{row}\n")
    message = load_error(path)
    assert_at(message, path, 4, "fields")
    assert f"expected 2 fields as in the header, found {found}" in message


def test_line_numbers_count_blank_lines(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n\n0,0\n\n\n1,x\n")
    assert_at(load_error(path), path, 6, "not a number")


@pytest.mark.parametrize(
    ("row", "column", "text"),
    [
        ("abc,1", "time_s", "abc"),
        ("2,fast", "speed_mps", "fast"),
        ("2,1.2.3", "speed_mps", "1.2.3"),
    ],
)
def test_non_numeric_value(tmp_path: Path, row: str, column: str, text: str) -> None:
    path = write_csv(tmp_path, f"time_s,speed_mps\n0,0\n1,1\n{row}\n")
    message = load_error(path)
    assert_at(message, path, 4, "not a number")
    assert f"'{column}'" in message
    assert f"'{text}'" in message


def test_empty_value(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n0,0\n1,\n")
    message = load_error(path)
    assert_at(message, path, 3, "empty value")
    assert "'speed_mps'" in message


def test_quoted_newline_in_value_stays_one_line(tmp_path: Path) -> None:
    path = write_csv(tmp_path, 'time_s,speed_mps\n0,0\n1,"4\nx"\n')
    message = load_error(path)
    assert "not a number" in message


@pytest.mark.parametrize(
    ("row", "column"),
    [
        ("nan,1", "time_s"),
        ("2,NaN", "speed_mps"),
        ("2,inf", "speed_mps"),
        ("-Infinity,1", "time_s"),
    ],
)
def test_nan_or_infinite_value(tmp_path: Path, row: str, column: str) -> None:
    path = write_csv(tmp_path, f"time_s,speed_mps\n0,0\n1,1\n{row}\n")
    message = load_error(path)
    assert_at(message, path, 4, "NaN or infinite")
    assert f"'{column}'" in message


def test_negative_speed(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n0,0\n1,-0.5\n")
    message = load_error(path)
    assert_at(message, path, 3, "negative")
    assert "-0.5" in message


def test_negative_zero_speed_is_zero(tmp_path: Path) -> None:
    cycle = load_cycle_csv(write_csv(tmp_path, "time_s,speed_mps\n0,-0.0\n1,1\n"))
    assert cycle.speed_mps[0] == 0.0 and not np.signbit(cycle.speed_mps[0])


def test_time_repeated(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n1,0\n2,1\n3,1\n3,2\n")
    message = load_error(path)
    assert_at(message, path, 5, "not increasing")
    assert message.endswith("time_s not increasing: 3 after 3")


def test_time_decreasing(tmp_path: Path) -> None:
    path = write_csv(tmp_path, "time_s,speed_mps\n0,0\n5,1\n4.5,1\n")
    message = load_error(path)
    assert_at(message, path, 4, "not increasing")
    assert "4.5 after 5" in message


def test_malformed_csv(tmp_path: Path) -> None:
    path = tmp_path / "huge_field.csv"
    path.write_text("time_s,speed_mps\n0,0\n1," + "9" * 200_000 + "\n", encoding="utf-8")
    assert_at(load_error(path), path, 3, "malformed CSV")


# --- resampling --------------------------------------------------------------------------


def test_resample_half_second_doubles_points() -> None:
    cycle = load_cycle("wltc3b")
    fine = cycle.resample(0.5)
    assert len(fine.time_s) == 2 * len(cycle.time_s) - 1
    assert fine.time_s[0] == cycle.time_s[0] and fine.time_s[-1] == cycle.time_s[-1]
    np.testing.assert_allclose(np.diff(fine.time_s), 0.5)
    assert fine.distance_m == pytest.approx(cycle.distance_m, rel=1e-3)
    np.testing.assert_array_equal(fine.speed_mps[::2], cycle.speed_mps)
    assert fine.name == cycle.name and fine.source == cycle.source


def test_resample_same_step_returns_same_data() -> None:
    cycle = load_cycle("hwfet")
    same = cycle.resample(1.0)
    assert same is cycle
    assert same.time_s is cycle.time_s and same.speed_mps is cycle.speed_mps


def test_resample_two_seconds_keeps_last_point_on_grid() -> None:
    cycle = load_cycle("us06")  # 600 s: the end is on a 2 s grid
    coarse = cycle.resample(2.0)
    assert len(coarse.time_s) == 301
    assert coarse.time_s[-1] == 600.0
    assert coarse.speed_mps[-1] == cycle.speed_mps[-1]
    np.testing.assert_array_equal(coarse.speed_mps, cycle.speed_mps[::2])


def test_resample_two_seconds_drops_last_point_off_grid() -> None:
    cycle = load_cycle("hwfet")  # 765 s: the end is not on a 2 s grid
    coarse = cycle.resample(2.0)
    assert coarse.time_s[-1] == 764.0
    assert len(coarse.time_s) == 383


def test_resample_snaps_end_within_tolerance(tmp_path: Path) -> None:
    cycle = load_cycle_csv(write_csv(tmp_path, "time_s,speed_mps\n0,0\n0.7,7\n"))
    fine = cycle.resample(0.1)  # 7 * 0.1 == 0.7000000000000001 in floating point
    assert len(fine.time_s) == 8
    assert fine.time_s[-1] == 0.7
    np.testing.assert_allclose(fine.speed_mps, np.arange(8.0), atol=1e-12)


def test_resample_nonuniform_cycle(tmp_path: Path) -> None:
    cycle = load_cycle_csv(write_csv(tmp_path, "time_s,speed_mps\n5,0\n5.5,1\n7,4\n"))
    uniform = cycle.resample(1.0)
    np.testing.assert_array_equal(uniform.time_s, [5.0, 6.0, 7.0])
    np.testing.assert_allclose(uniform.speed_mps, [0.0, 2.0, 4.0])


@pytest.mark.parametrize("dt", [0.0, -1.0, float("nan"), float("inf")])
def test_resample_bad_step(dt: float) -> None:
    with pytest.raises(InputDataError) as info:
        load_cycle("hwfet").resample(dt)
    message = str(info.value)
    assert "\n" not in message
    assert "hwfet" in message and "time step" in message


def test_resample_step_longer_than_cycle(tmp_path: Path) -> None:
    cycle = load_cycle_csv(write_csv(tmp_path, "time_s,speed_mps\n0,0\n1,1\n", name="short.csv"))
    with pytest.raises(InputDataError, match=r"short.*longer than the cycle"):
        cycle.resample(5.0)


# --- speed_at ----------------------------------------------------------------------------


@pytest.fixture
def ramp() -> DriveCycle:
    return DriveCycle(
        name="ramp",
        time_s=np.array([10.0, 20.0, 30.0]),
        speed_mps=np.array([1.0, 3.0, 2.0]),
        source="test",
    )


def test_speed_at_interpolates(ramp: DriveCycle) -> None:
    assert ramp.speed_at(10.0) == 1.0
    assert ramp.speed_at(15.0) == pytest.approx(2.0)
    assert ramp.speed_at(25.0) == pytest.approx(2.5)
    assert ramp.speed_at(30.0) == 2.0
    assert isinstance(ramp.speed_at(15), float)


def test_speed_at_clamps(ramp: DriveCycle) -> None:
    assert ramp.speed_at(0.0) == 1.0  # first value before the start
    assert ramp.speed_at(-1e9) == 1.0
    assert ramp.speed_at(31.0) == 2.0  # last value held after the end
    assert ramp.speed_at(1e9) == 2.0


def test_speed_at_array(ramp: DriveCycle) -> None:
    result = ramp.speed_at(np.array([0.0, 15.0, 25.0, 99.0]))
    assert isinstance(result, np.ndarray)
    np.testing.assert_allclose(result, [1.0, 2.0, 2.5, 2.0])


def test_speed_at_matches_builtin_samples() -> None:
    cycle = load_cycle("us06")
    np.testing.assert_array_equal(cycle.speed_at(cycle.time_s), cycle.speed_mps)


# --- DriveCycle invariants -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("time_s", "speed_mps", "word"),
    [
        ([0.0], [0.0], "at least 2"),
        ([0.0, 1.0], [0.0], "1-D"),
        ([0.0, 0.0], [0.0, 1.0], "increasing"),
        ([0.0, 1.0], [0.0, -1.0], ">= 0"),
        ([0.0, np.nan], [0.0, 1.0], "finite"),
    ],
)
def test_drive_cycle_rejects_bad_arrays(
    time_s: list[float], speed_mps: list[float], word: str
) -> None:
    with pytest.raises(InputDataError, match=re.escape(word)) as info:
        DriveCycle(name="bad", time_s=np.array(time_s), speed_mps=np.array(speed_mps), source="x")
    assert str(info.value).startswith("cycle 'bad': ")


def test_drive_cycle_copies_input() -> None:
    t = np.array([0.0, 1.0])
    cycle = DriveCycle(name="c", time_s=t, speed_mps=np.array([1, 2]), source="x")
    t[1] = 5.0
    assert cycle.time_s[1] == 1.0
    assert cycle.speed_mps.dtype == np.float64


def test_the_cli_writes_the_shipped_stop_and_go_trace(tmp_path: Path, capsys) -> None:
    from ecoacc_codegen.cli.main import main

    path = tmp_path / "sg.csv"
    assert main(["cycles", "--stop-and-go", str(path)]) == 0
    assert load_cycle(path).speed_mps.tolist() == load_cycle("stopgo").speed_mps.tolist()
    assert "900" in capsys.readouterr().out


def test_a_reversed_cycle_is_the_trace_backwards() -> None:
    forward, backward = load_cycle("us06"), load_cycle("reversed:US06")
    assert backward.name == "reversed:us06" and cycle_spec(backward) == "reversed:us06"
    assert np.array_equal(backward.speed_mps, forward.speed_mps[::-1])
    assert backward.distance_m == pytest.approx(forward.distance_m)
    assert load_cycle(cycle_spec(backward)).speed_mps.tolist() == backward.speed_mps.tolist()


def test_validation_cycles_refuse_a_reversed_evaluation_cycle(tmp_path: Path) -> None:
    path = write_csv(tmp_path, '[validation]\ncycles = ["reversed:wltc3b"]\n', "bad.toml")
    with pytest.raises(ConfigError, match="evaluation cycle"):
        load_config(path)
