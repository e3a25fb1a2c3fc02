"""Tests for the ``ecoacc`` command line, run in-process (plus one console-script check)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.policies import HEADLINE_KEYS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

REQUIRED_ROW_KEYS = {
    "policy",
    "cycle",
    "protocol",
    "distance_m",
    "energy_kWh",
    "model_energy_kWh",
    "km_per_kWh",
    "ratio_vs_front_pct",
    "min_gap_m",
    "max_gap_m",
    "collisions",
    "gap_violations",
}


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """Run ``ecoacc ARGV`` in-process; return (exit status, stdout, stderr)."""
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> Any:
    status, out, err = run_cli(capsys, *argv, "--json")
    assert status == 0, err
    return json.loads(out)


def assert_png(path: Path) -> None:
    assert path.is_file(), f"{path} not written"
    assert path.read_bytes()[:8] == PNG_SIGNATURE


@pytest.fixture
def short_cycle(write_file) -> Path:
    """A valid 60 s user cycle: 0 -> 10 m/s in 30 s, then back to 0."""
    lines = ["time_s,speed_mps"]
    lines += [f"{t},{10.0 * min(t, 60 - t) / 30:.4f}" for t in range(61)]
    return write_file("\n".join(lines) + "\n", "cycles/short.csv")


# --- config / keys / cycles -------------------------------------------------------------------


def test_config_show_prints_parseable_toml(capsys) -> None:
    status, out, err = run_cli(capsys, "config", "show")
    assert (status, err) == (0, "")
    parsed = tomllib.loads(out)
    assert parsed["vehicle"]["mass_kg"] == 1600.0
    assert parsed["simulation"]["time_step_s"] == 1.0


def test_config_show_with_override(capsys, write_file) -> None:
    path = write_file("[vehicle]\nmass_kg = 1450.0\n")
    status, out, _ = run_cli(capsys, "config", "show", "--config", str(path))
    assert status == 0
    parsed = tomllib.loads(out)
    assert parsed["vehicle"]["mass_kg"] == 1450.0
    assert parsed["vehicle"]["gear_ratio"] == 7.4
    assert str(path) in out.splitlines()[0]


def test_config_keys_lists_every_key(capsys) -> None:
    status, out, _ = run_cli(capsys, "config", "keys")
    assert status == 0
    first_words = [line.split()[0] for line in out.splitlines() if line.strip()]
    assert "vehicle.mass_kg" in first_words
    assert "simulation.time_step_s" in first_words
    mass_line = next(line for line in out.splitlines() if line.startswith("vehicle.mass_kg"))
    assert "1600.0" in mass_line


def test_cycles_lists_the_builtins(capsys) -> None:
    status, out, _ = run_cli(capsys, "cycles")
    assert status == 0
    for name in ("hwfet", "us06", "wltc3b"):
        assert any(line.split()[:1] == [name] for line in out.splitlines()), name


def test_cycles_checks_a_user_file(capsys, short_cycle: Path) -> None:
    status, out, _ = run_cli(capsys, "cycles", str(short_cycle))
    assert status == 0
    assert "short" in out
    assert "300.0" in out  # distance of the triangle: 0.5 * 60 s * 10 m/s


# --- evaluate ---------------------------------------------------------------------------------


def test_evaluate_one_run_prints_one_json_object(capsys) -> None:
    row = run_json(capsys, "evaluate", "--policy", "idm", "--cycle", "hwfet")
    assert isinstance(row, dict)
    assert REQUIRED_ROW_KEYS.issubset(row), REQUIRED_ROW_KEYS - set(row)
    assert list(row)[: len(HEADLINE_KEYS)] == list(HEADLINE_KEYS)
    assert (row["policy"], row["cycle"], row["protocol"]) == ("idm", "hwfet", "paper")
    assert row["collisions"] == 0
    assert row["distance_m"] > 0
    assert row["energy_kWh"] > 0
    assert row["min_gap_m"] > 0


def test_evaluate_two_policies_print_a_list(capsys) -> None:
    rows = run_json(capsys, "evaluate", "--policy", "front,idm", "--cycle", "us06")
    assert isinstance(rows, list)
    assert [r["policy"] for r in rows] == ["front", "idm"]
    assert all(r["cycle"] == "us06" for r in rows)
    assert rows[0]["ratio_vs_front_pct"] == 100.0
    assert rows[1]["collisions"] == 0


def test_evaluate_reports_a_trace_the_front_vehicle_cannot_follow(capsys) -> None:
    row = run_json(capsys, "evaluate", "--policy", "front", "--cycle", "us06", "--json")
    assert row["trace_deficit_steps"] == 2 and row["trace_max_speed_deficit_mps"] > 0.1
    code, out, _ = run_cli(capsys, "evaluate", "--policy", "front,idm", "--cycle", "us06,hwfet")
    assert code == 0
    notes = [line for line in out.splitlines() if line.startswith("note:")]
    assert len(notes) == 1 and "trace of us06" in notes[0] and "2 steps below it" in notes[0]


def test_evaluate_trip_protocol(capsys) -> None:
    rows = run_json(
        capsys, "evaluate", "--policy", "front,idm", "--cycle", "us06", "--protocol", "trip"
    )
    assert [r["protocol"] for r in rows] == ["trip", "trip"]
    idm = rows[1]
    assert idm["policy"] == "idm"
    assert idm["trip_completed"] is True
    assert idm["collisions"] == 0


def test_evaluate_both_protocols(capsys) -> None:
    rows = run_json(capsys, "evaluate", "--policy", "idm", "--cycle", "hwfet", "--protocol", "both")
    assert sorted(r["protocol"] for r in rows) == ["paper", "trip"]
    trip = next(r for r in rows if r["protocol"] == "trip")
    assert trip["trip_completed"] is True


def test_evaluate_table_output(capsys) -> None:
    status, out, _ = run_cli(capsys, "evaluate", "--policy", "front,idm", "--cycle", "us06")
    assert status == 0
    assert "front" in out
    assert "idm" in out


def test_evaluate_plot_writes_a_png(capsys, tmp_path: Path) -> None:
    plot = tmp_path / "plots" / "x.png"
    status, _, err = run_cli(
        capsys, "evaluate", "--policy", "idm", "--cycle", "us06", "--plot", str(plot)
    )
    assert status == 0, err
    assert_png(plot)


def test_evaluate_user_csv_cycle(capsys, short_cycle: Path) -> None:
    rows = run_json(capsys, "evaluate", "--policy", "front,idm", "--cycle", str(short_cycle))
    assert [(r["policy"], r["cycle"]) for r in rows] == [("front", "short"), ("idm", "short")]
    front, idm = rows
    assert front["distance_m"] == pytest.approx(300.0, rel=1e-6)
    assert idm["collisions"] == 0
    assert idm["distance_m"] > 0


def test_evaluate_config_changes_the_result(capsys, write_file) -> None:
    path = write_file("[simulation]\ninitial_gap_m = 80.0\n")
    base = run_json(capsys, "evaluate", "--policy", "idm", "--cycle", "us06")
    moved = run_json(
        capsys, "evaluate", "--policy", "idm", "--cycle", "us06", "--config", str(path)
    )
    assert moved["max_gap_m"] >= 80.0
    assert moved["max_gap_m"] != base["max_gap_m"]


# --- bad inputs -------------------------------------------------------------------------------


NEGATIVE_SPEED_CSV = "time_s,speed_mps\n0,0\n1,1.5\n2,-0.5\n3,0\n"


@pytest.mark.parametrize(
    ("argv", "files", "expected"),
    [
        pytest.param(
            ["evaluate", "--policy", "idm,bogus", "--cycle", "us06"],
            {},
            ["unknown policy 'bogus'"],
            id="unknown-policy",
        ),
        pytest.param(
            ["evaluate", "--policy", "idm", "--cycle", "nosuchcycle"],
            {},
            ["unknown cycle 'nosuchcycle'"],
            id="unknown-cycle",
        ),
        pytest.param(
            ["evaluate", "--policy", "idm", "--cycle", "{bad.csv}"],
            {"bad.csv": NEGATIVE_SPEED_CSV},
            ["{bad.csv}:4:", "negative"],
            id="cycle-negative-speed",
        ),
        pytest.param(
            ["cycles", "{bad.csv}"],
            {"bad.csv": NEGATIVE_SPEED_CSV},
            ["{bad.csv}:4:", "negative"],
            id="cycles-negative-speed",
        ),
        pytest.param(
            ["evaluate", "--policy", "idm", "--cycle", "us06", "--config", "{bad.toml}"],
            {"bad.toml": "[vehicle]\nmass_kg = -1.0\n"},
            ["{bad.toml}", "'vehicle.mass_kg'"],
            id="config-negative-mass",
        ),
        pytest.param(
            ["config", "show", "--config", "{bad.toml}"],
            {"bad.toml": "[vehicle]\nmass_kg = -1.0\n"},
            ["{bad.toml}", "'vehicle.mass_kg'"],
            id="config-show-negative-mass",
        ),
        pytest.param(
            ["evaluate", "--policy", "idm", "--cycle", "us06", "--config", "{missing.toml}"],
            {},
            ["{missing.toml}", "cannot read config file"],
            id="config-missing",
        ),
        pytest.param(
            ["fit-motor", "--out", "{out}", "--config", "{missing.toml}"],
            {},
            ["{missing.toml}", "cannot read config file"],
            id="fit-motor-config-missing",
        ),
        pytest.param(
            ["cycles", "--config", "{missing.toml}"],
            {},
            ["{missing.toml}", "cannot read config file"],
            id="cycles-config-missing",
        ),
        pytest.param(
            ["config", "keys", "--config", "{bad.toml}"],
            {"bad.toml": "[vehicle]\nmass_kg = -1.0\n"},
            ["{bad.toml}", "'vehicle.mass_kg'"],
            id="config-keys-negative-mass",
        ),
    ],
)
def test_bad_input_is_one_error_line(
    capsys, tmp_path: Path, argv: list[str], files: dict[str, str], expected: list[str]
) -> None:
    names = {name: str(tmp_path / name) for name in ("bad.csv", "bad.toml", "missing.toml", "out")}
    for name, text in files.items():
        Path(names[name]).write_text(text, encoding="utf-8")

    def fill(text: str) -> str:
        for name, path in names.items():
            text = text.replace("{" + name + "}", path)
        return text

    status, out, err = run_cli(capsys, *(fill(arg) for arg in argv))
    assert status == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("ecoacc: error: ")
    for part in expected:
        assert fill(part) in lines[0]
    assert not (tmp_path / "out").exists()


def test_argparse_usage_error_exits_2(capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "--protocol", "sideways"])
    assert info.value.code == 2
    assert "sideways" in capsys.readouterr().err


# --- fit-motor --------------------------------------------------------------------------------


def test_fit_motor_writes_json_and_png(capsys, tmp_path: Path) -> None:
    out = tmp_path / "fit"
    status, stdout, err = run_cli(capsys, "fit-motor", "--out", str(out))
    assert status == 0, err
    fit = json.loads((out / "motor_fit.json").read_text(encoding="utf-8"))
    assert 0 <= fit["power_rrmse"] < 0.1917
    assert 0 <= fit["limit_rrmse"] < 0.3
    assert len(fit["power_coeffs"]) == 6
    assert_png(out / "motor_fit.png")
    assert "RRMSE" in stdout


def test_fit_motor_json_prints_the_fit(capsys, tmp_path: Path) -> None:
    out = tmp_path / "fit"
    fit = run_json(capsys, "fit-motor", "--out", str(out))
    assert fit["power_rrmse"] < 0.1917
    assert fit["limit_rrmse"] < 0.3
    assert fit == json.loads((out / "motor_fit.json").read_text(encoding="utf-8"))


# --- console script ---------------------------------------------------------------------------


def test_console_script_help() -> None:
    script = Path(sys.executable).parent / "ecoacc"
    if not script.exists():
        found = shutil.which("ecoacc")
        if found is None:
            pytest.skip("the ecoacc console script is not installed")
        script = Path(found)
    done = subprocess.run(
        [str(script), "--help"], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: ecoacc")
    for command in ("config", "cycles", "fit-motor", "evaluate", "pipeline", "report", "hil"):
        assert command in done.stdout
