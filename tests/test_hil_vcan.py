"""Runs tests/vcan/ on a real vcan0: directly where the kernel has SocketCAN and vcan0 is
up, otherwise inside user-mode Linux (ecoacc_codegen.hil.uml), reporting its exit status;
and the plant shim on python-can's ``virtual`` interface (no kernel CAN needed): the bus
keys, external-ECU mode with nothing answering, the frame log formats."""

from __future__ import annotations

import csv
import json
import sys
from dataclasses import replace
from pathlib import Path

import can
import cantools
import pytest

from ecoacc_codegen.can.e2e import P01_COUNTER_MODULO
from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping
from ecoacc_codegen.errors import ConfigError, EcoAccError
from ecoacc_codegen.hil.batch import HilBatch, hil_unavailable, result_name, run_hil_batch
from ecoacc_codegen.hil.link import NoAnswerError
from ecoacc_codegen.hil.runner import HilRequest, bus_arguments, check_bus_config, run_hil
from ecoacc_codegen.hil.uml import (
    interface_exists,
    kernel_has_can,
    run_in_uml,
    uml_available,
    want_uml,
)
from ecoacc_codegen.resources import dbc_path

ROOT = Path(__file__).resolve().parents[1]
GENERATED = ROOT / "generated"


@pytest.mark.slow
def test_vcan_cases_pass_on_a_real_vcan0():
    if kernel_has_can() and interface_exists("vcan0"):
        pytest.skip("vcan0 is up here: tests/vcan/ ran in this session directly")
    if not uml_available():
        pytest.fail("no SocketCAN and no user-mode Linux: run scripts/setup.sh")
    command = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-p",
        "no:cacheprovider",
        "-s",
        str(ROOT / "tests" / "vcan"),
    ]
    result = run_in_uml(command, cwd=ROOT, timeout_s=1500)
    print(result.output[-6000:])
    assert result.returncode == 0, result.output[-4000:]
    assert " passed" in result.output and " skipped" not in result.output.splitlines()[-1]


def _write_cycle(path: Path, speeds) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [f"{t},{v!r}" for t, v in enumerate(speeds)]
    path.write_text("time_s,speed_mps\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return str(path)


@pytest.mark.slow
def test_a_user_cycle_runs_over_vcan0_like_a_builtin(tmp_path, monkeypatch, capsys):
    """Two 30 s user CSVs by relative path (one ends at 22 m/s) under the trip protocol:
    files named after the stems, the front car braking at 2.5 m/s² after the trace."""
    if (why := hil_unavailable("vcan0")) is not None:
        pytest.fail(f"no HiL here: {why}")
    monkeypatch.chdir(tmp_path)
    _write_cycle(
        tmp_path / "cycles" / "my cycle.csv", [10.0 * min(t, 30 - t) / 15 for t in range(31)]
    )
    _write_cycle(tmp_path / "cycles" / "ends_moving.csv", [min(1.1 * t, 22.0) for t in range(31)])
    argv = ["hil", "--policy", "dp1", "--cycle", "cycles/my cycle.csv,cycles/ends_moving.csv"]
    argv += ["--protocol", "trip", "--generated", str(GENERATED), "--out", "out", "--json"]
    status = main(argv)
    captured = capsys.readouterr()
    assert status == 0, captured.err
    rows = json.loads(captured.out)
    assert [row["cycle"] for row in rows] == ["my cycle", "ends_moving"]
    for row in rows:
        assert row["collisions"] == 0 and row["trip_completed"] is True
        agreement = row["sil_agreement"]
        assert agreement["identical_steps"] == agreement["steps_compared"] > 30
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == [
        f"hil-dp1-{c}.{x}" for c in ("ends_moving", "my_cycle") for x in ("asc", "csv", "json")
    ]
    with (tmp_path / "out" / "hil-dp1-ends_moving.csv").open() as f:
        front = [float(r["front_speed_mps"]) for r in csv.DictReader(f)]
    assert front[30:41] == pytest.approx(
        [22.0, 19.5, 17.0, 14.5, 12.0, 9.5, 7.0, 4.5, 2.0, 0.0, 0.0]
    )
    assert "cycle 'ends_moving' ends at 22.0 m/s, not at rest" in captured.err


# -- the shim on any python-can interface (python-can's `virtual` bus: no UML needed) -------

_STATE_FRAME = 0x120  # EcoAccState in hil/ecoacc.dbc


def _virtual(channel: str, **hil) -> Config:
    keys = {"interface": "virtual", "channel": channel, "realtime_period_s": 0.05, **hil}
    return config_from_mapping({"hil": keys})


def test_the_hil_bus_keys_are_checked():
    assert config_from_mapping({"hil": {"log_format": "mf4"}}).hil.log_format == "mf4"
    for key, value, problem in (
        ("log_format", "csv", "must be one of asc, blf, mf4"),
        ("bitrate", 0, "must be a whole number > 0"),
        ("interface", "pcan usb", "must be a python-can interface name"),
        ("channel", "", "must be a channel name"),
        ("external_wait_s", 0.0, "must be > 0"),
    ):
        with pytest.raises(ConfigError, match=problem):
            config_from_mapping({"hil": {key: value}})
    with pytest.raises(EcoAccError, match=r"'nope' is not a python-can interface .*pcan"):
        check_bus_config(config_from_mapping({"hil": {"interface": "nope"}}).hil)
    with pytest.raises(EcoAccError, match="at most 15 characters"):
        check_bus_config(config_from_mapping({"hil": {"channel": "PCAN_USBBUS1_LONG"}}).hil)


def test_the_bit_rate_goes_only_to_interfaces_that_set_one():
    pcan = config_from_mapping(
        {"hil": {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 250000}}
    )
    assert bus_arguments(pcan.hil) == {
        "interface": "pcan",
        "channel": "PCAN_USBBUS1",
        "bitrate": 250000,
    }
    assert bus_arguments(Config().hil) == {"interface": "socketcan", "channel": "vcan0"}
    assert "bitrate" not in bus_arguments(_virtual("x").hil)


def test_user_mode_linux_is_only_for_socketcan_on_vcan():
    assert want_uml("auto", "virtual", "x") is False
    assert want_uml("never", "pcan", "PCAN_USBBUS1") is False
    with pytest.raises(EcoAccError, match="not interface pcan"):
        want_uml("always", "pcan", "PCAN_USBBUS1")
    if not kernel_has_can():
        with pytest.raises(EcoAccError, match="no SocketCAN, so there is no can0"):
            want_uml("auto", "socketcan", "can0")


def test_the_ecu_process_needs_socketcan_and_external_faults_stay_on_the_plant():
    batch = HilBatch(policies=("dp1",), cycles=("us06",), generated=GENERATED)
    with pytest.raises(EcoAccError, match=r"SocketCAN only.*--ecu external"):
        run_hil_batch(_virtual("x"), batch)
    external = replace(batch, ecu="external", faults="kill=5")
    with pytest.raises(EcoAccError, match=r"--inject kill: .*--ecu process"):
        run_hil_batch(_virtual("x"), external)


def test_external_mode_with_nothing_on_the_bus_fails_clearly(tmp_path, capsys):
    """The plant sends its first state each period, then gives up with one error line."""
    config = tmp_path / "hil.toml"
    config.write_text(
        '[hil]\ninterface = "virtual"\nchannel = "no-ecu"\nexternal_wait_s = 0.3\n'
        "realtime_period_s = 0.05\n"
    )
    listener = can.Bus(interface="virtual", channel="no-ecu")
    try:
        status = main(["hil", "--config", str(config), "--ecu", "external", "--cycle", "us06"])
        heard = _drain(listener)
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert status == 2
    assert "no valid EcoAccCommand on virtual/no-ecu within 0.3 s: is the ECU running?" in err
    # what went out are EcoAccState frames of the cycle's first state, one per period
    db = cantools.database.load_file(str(dbc_path()))
    assert len(heard) >= 2 and all(m.arbitration_id == _STATE_FRAME for m in heard)
    states = [db.decode_message(m.arbitration_id, bytes(m.data)) for m in heard]
    counters = [k % P01_COUNTER_MODULO for k in range(len(states))]
    assert [s["AliveCounter"] for s in states] == counters
    assert all(s["Valid"] == 1 for s in states)
    first = {k: states[0][k] for k in ("Gap", "HostSpeed", "FrontSpeed")}
    assert all({k: s[k] for k in first} == first for s in states)
    assert f"({len(heard)} EcoAccState frames sent, 0 frames received)" in err


def _drain(bus) -> list:
    frames = []
    while (msg := bus.recv(timeout=0)) is not None:
        frames.append(msg)
    return frames


@pytest.mark.parametrize("log_format", ["asc", "blf", "mf4"])
def test_the_frame_log_reads_back_with_python_can_and_decodes_with_the_dbc(log_format, tmp_path):
    """The shim's frames (here: an external run that nothing answers) in each log format."""
    channel = f"log-{log_format}"
    config = _virtual(channel, external_wait_s=0.2, log_format=log_format)
    listener = can.Bus(interface="virtual", channel=channel)
    request = HilRequest(None, "us06", GENERATED, ecu="external", out_dir=tmp_path)
    try:
        with pytest.raises(NoAnswerError):
            run_hil(config, request)
        heard = _drain(listener)
    finally:
        listener.shutdown()
    log = tmp_path / f"hil-external-us06.{log_format}"
    db = cantools.database.load_file(str(dbc_path()))
    logged = list(can.LogReader(log))
    assert [bytes(m.data) for m in logged] == [bytes(m.data) for m in heard]
    for msg in logged:
        assert msg.arbitration_id == _STATE_FRAME and not msg.is_rx
        db.decode_message(msg.arbitration_id, bytes(msg.data))


def test_a_user_cycles_runs_are_named_after_its_stem(tmp_path):
    """A user CSV by absolute path: the frame log (written even when nothing answers) is
    named after the file's stem, its odd characters replaced."""
    cycle = _write_cycle(tmp_path / "cycles" / "my cycle (v2).csv", [0.0, 5.0, 10.0, 5.0, 0.0])
    config = _virtual("user-cycle", external_wait_s=0.2)
    request = HilRequest(None, cycle, GENERATED, ecu="external", out_dir=tmp_path / "out")
    with pytest.raises(NoAnswerError):
        run_hil(config, request)
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["hil-external-my_cycle__v2_.asc"]
    assert result_name("dp1", "my cycle (v2)") == "hil-dp1-my_cycle__v2_.json"


def test_hil_refuses_a_bad_cycle_in_one_line(tmp_path, capsys):
    (tmp_path / "a").mkdir()
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    twins = [_write_cycle(tmp_path / d / "x.csv", [0.0, 1.0, 0.0]) for d in ("a", "b")]
    for cycles, problem in (
        ("nope.csv", "unknown cycle 'nope.csv': not a built-in (hwfet, nedc, stopgo, "),
        (str(folder), "is a directory, not a CSV file"),
        (",".join(twins), "are both named 'x'"),
    ):
        status = main(["hil", "--policy", "dp1", "--cycle", cycles, "--generated", str(GENERATED)])
        err = capsys.readouterr().err
        assert status == 2
        assert len(err.splitlines()) == 1 and problem in err, err


# -- scenarios over the bus ------------------------------------------------------------

_CUT_IN_AND_DROPOUT = """\
description = "72 km/h: a car cuts in 15 m ahead at 15 m/s, then 3 s without a valid target"
initial_gap_m = 40
[trace]
speed_mps = 20.0
duration_s = 25.0

[noise]
seed = 2

[[event]]
kind = "cut_in"
time_s = 8.0
gap_m = 15.0
speed_mps = 15.0

[[event]]
kind = "dropout"
time_s = 14.0
duration_s = 3.0
"""


@pytest.mark.slow
def test_a_scenario_over_vcan0_gives_the_software_loops_commands(tmp_path, capsys):
    """A 25 s cut-in with a dropout and radar noise, dp1 and adp over vcan0: the commands are
    those of the exported C on the bus's values, step by step; against the C on exact values
    they differ by the CAN quantisation; the dropout goes out as Valid = 0."""
    if (why := hil_unavailable("vcan0")) is not None:
        pytest.fail(f"no HiL here: {why}")
    path = tmp_path / "cut_in_dropout.toml"
    path.write_text(_CUT_IN_AND_DROPOUT, encoding="utf-8")
    out = tmp_path / "out"
    argv = ["hil", "--policy", "dp1,adp", "--scenario", str(path), "--generated", str(GENERATED)]
    status = main([*argv, "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    rows = json.loads(captured.out)
    assert [(r["policy"], r["scenario"]) for r in rows] == [
        ("dp1", "cut_in_dropout"),
        ("adp", "cut_in_dropout"),
    ]
    for row in rows:
        assert row["runner"] == "hil" and row["transport"] == "socketcan:vcan0"
        assert row["collision"] is False and row["avoidable"] is True
        assert row["time_without_target_s"] == 3.0 and row["deadline_misses"] == 0
        bus, exact = row["sil_agreement"]["bus_values"], row["sil_agreement"]["exact_values"]
        assert bus["identical_steps"] == bus["steps_compared"] == bus["steps_hil"] == 25
        assert bus["max_speed_difference_mps"] == 0.0 and bus["max_gap_difference_m"] == 0.0
        assert exact["steps_compared"] == 25 and exact["max_command_difference_N"] > 0.0
        # the bus's quantisation can move ADP's bounded search to a neighbouring candidate
        # (today's network: 9.10 s over the bus against 9.27 s on exact values)
        sil_ttc_s = row["sil_agreement"]["sil"]["min_ttc_s"]
        assert row["min_ttc_s"] == pytest.approx(sil_ttc_s, abs=0.25)
    dp1 = rows[0]["sil_agreement"]["exact_values"]
    # dp1 (a table lookup) on rounded inputs: the MotorForce signal's 0.02 N step, the gap's
    # 0.01 m rounding where the safety check caps the close cut-in, and where two of its
    # fine candidate speeds nearly tie, the neighbouring one (today's table: 3 of 25 steps)
    defaults = Config()
    candidate_N = defaults.dp.forward_refine_step_mps * defaults.vehicle.mass_kg
    candidate_N /= defaults.simulation.time_step_s
    assert dp1["max_command_difference_N"] <= candidate_N + 10.0
    assert dp1["max_speed_difference_mps"] <= defaults.dp.forward_refine_step_mps
    db = cantools.database.load_file(str(dbc_path()))
    states = [
        db.decode_message(m.arbitration_id, bytes(m.data))
        for m in can.LogReader(out / "hil-dp1-cut_in_dropout.asc")
        if m.arbitration_id == _STATE_FRAME
    ]
    assert len(states) == 25
    assert [k for k, s in enumerate(states) if s["Valid"] == 0] == [14, 15, 16]
    assert states[8]["Gap"] == pytest.approx(15.0, abs=1.0)  # the cut-in, with radar noise
    assert sorted(p.name for p in out.iterdir()) == [
        f"hil-{p}-cut_in_dropout.{x}" for p in ("adp", "dp1") for x in ("asc", "csv", "json")
    ]


def test_hil_refuses_a_bad_scenario_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[trace]\nspeed_mps = 20\n", encoding="utf-8")
    broken = tmp_path / "broken.toml"
    broken.write_text("cycle = [\n", encoding="utf-8")
    late = tmp_path / "late.toml"
    late.write_text("cycle = 'hwfet'\nactuator_delay_s = 0.5\n", encoding="utf-8")
    base = ["hil", "--policy", "dp1", "--generated", str(GENERATED)]
    for args, problem in (
        (["--scenario", "cut_in_nowhere"], "unknown scenario 'cut_in_nowhere': no such file"),
        (["--scenario", str(tmp_path / "x" / "gone.toml")], "cannot read scenario file"),
        (["--scenario", str(bad)], "bad.toml: 'trace.duration_s' is required"),
        (["--scenario", str(broken)], "broken.toml: not valid TOML"),
        (["--scenario", str(late)], "'actuator_delay_s' must be a whole number of control"),
        (["--scenario", "dropout_mid_cruise,dropout_mid_cruise"], "are both named"),
        ([], "give --cycle NAMES, --scenario FILES or --scenario-suite"),
        (["--scenario-suite", "--protocol", "trip"], "--protocol trip is for cycles"),
    ):
        status = main(base + args)
        err = capsys.readouterr().err
        assert status == 2
        assert len(err.splitlines()) == 1 and problem in err, err
