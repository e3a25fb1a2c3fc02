"""The HiL over a real vcan0 (SocketCAN): every exported policy, the faults, candump.

Each run is the exported C as an ECU process against the Python plant in lock-step,
then the same C in the software loop: commands must be identical step by step.
"""

from __future__ import annotations

import csv
import json
import subprocess
import time
from collections import Counter

import pytest
from c_harness import GENERATED

from ecoacc_codegen.config import Config, config_from_mapping
from ecoacc_codegen.export.components import step_policies
from ecoacc_codegen.hil.link import FaultPlan
from ecoacc_codegen.hil.runner import HilRequest, run_hil

MANIFEST = json.loads((GENERATED / "manifest.json").read_text())
POLICIES = sorted(step_policies(MANIFEST))
CYCLE = "us06"


def _run(policy: str, faults: str | None = None, config: Config | None = None, **kw):
    request = HilRequest(policy, CYCLE, GENERATED, faults=FaultPlan.parse(faults), **kw)
    return run_hil(config or Config(), request)


@pytest.mark.parametrize("policy", POLICIES)
def test_policy_over_vcan0_agrees_with_the_software_loop(policy):
    row = _run(policy)
    assert row["transport"] == "socketcan:vcan0"
    assert row["collisions"] == 0 and row["gap_violations"] == 0
    agreement = row["sil_agreement"]
    assert agreement["identical_steps"] == agreement["steps_compared"] == agreement["steps_hil"]
    assert agreement["km_per_kWh_difference_pct"] == 0.0
    assert row["deadline_misses"] == 0 and row["plan_steps"] == row["held_steps"] == 0
    # every state frame is answered by a command and a command plan (the last plan comes
    # after the run's last step: not read)
    assert row["frames_rx"] == row["frames_tx"] + row["plan_frames"]
    assert row["plan_frames"] == row["frames_tx"] - 1
    print(
        f"{policy}: {row['steps_per_second']:.0f} steps/s, latency median "
        f"{row['latency_median_ms']:.3f} ms, p99 {row['latency_p99_ms']:.3f} ms"
    )


def _ecu(row):
    (instance,) = row["ecu"]["instances"]
    return instance


@pytest.mark.parametrize("policy", POLICIES)
def test_five_percent_frame_loss_costs_under_one_percent(policy, tmp_path):
    row = _run(policy, "drop=0.05,seed=1", out_dir=tmp_path)
    ecu = _ecu(row)
    assert row["collisions"] == 0 and row["gap_violations"] == 0
    assert row["injected"]["drop"] > 0
    assert row["deadline_misses"] >= row["injected"]["drop"] // 2
    # the frame after lost ones passes the E2E check (OKSOMELOST: within the allowed
    # counter jump) and is used; its step bridges the policy's history (no timeout here)
    assert ecu["some_lost"] > 0
    assert 0 < ecu["bridged_gaps"] <= ecu["some_lost"]
    # a missing command is replaced by the ECU's plan for that period where one arrived
    assert row["plan_steps"] > 2 * row["held_steps"]
    assert row["plan_steps"] + row["held_steps"] == row["deadline_misses"]
    assert abs(row["sil_agreement"]["km_per_kWh_difference_pct"]) < 1.0
    # the trajectory says what drove each step
    with (tmp_path / f"hil-{policy}-{CYCLE}.csv").open() as f:
        sources = Counter(r["command_source"] for r in csv.DictReader(f) if r["command_source"])
    assert sources["plan"] == row["plan_steps"] and sources["held"] == row["held_steps"]
    assert sum(sources.values()) == row["sil_agreement"]["steps_hil"]


def test_without_the_plan_a_missing_command_is_held():
    config = config_from_mapping({"hil": {"plan_steps": 0}})
    row = _run("dp1", "drop=0.05,seed=1", config=config)
    assert row["plan_frames"] == row["plan_steps"] == 0
    assert row["held_steps"] == row["deadline_misses"] > 0
    assert row["collisions"] == 0


@pytest.mark.parametrize(
    ("fault", "ecu_counter"),
    [
        ("crc=0.03", "bad_crc"),
        ("repeat=0.03", "repeated_counter"),
        ("skip=0.03", "skipped_counter"),
        ("unknown=0.05", "ignored_id"),
        ("length=0.05", "wrong_length"),
    ],
)
def test_each_frame_fault_is_detected_and_counted(fault, ecu_counter):
    row = _run("dp1", f"{fault},seed=2")
    kind = fault.split("=")[0]
    injected = row["injected"][kind]
    ecu = _ecu(row)
    assert injected > 0 and row["collisions"] == 0
    if kind == "crc":  # the frame after a bad one is used (OKSOMELOST), none is skipped
        assert ecu["bad_crc"] == injected and ecu["skipped_counter"] == 0
        assert 0 < ecu["some_lost"] <= injected
    else:
        assert ecu[ecu_counter] == injected
    if kind in ("unknown", "length"):
        assert row["deadline_misses"] == 0  # the valid frames still get their commands


def test_a_late_command_is_a_counted_deadline_miss():
    # held 150 ms: past the 100 ms lock-step deadline, but before the next one ends
    row = _run("dp1", "delay=50:150")
    ecu = _ecu(row)
    assert ecu["delayed"] == 600 // 50
    assert row["deadline_misses"] == ecu["delayed"]
    # each arrives one step late, as stale (the last step's after the run has ended)
    assert ecu["delayed"] - 1 <= row["dropped"].get("plant_stale", 0) <= ecu["delayed"]
    assert row["collisions"] == 0


def test_an_ecu_killed_mid_run_is_restarted_and_the_gap_is_held():
    row = _run("dp1", "kill=200")
    assert row["ecu"]["restarts"] == 1 and row["ecu"]["instances"][0] == {"killed": True}
    assert row["collisions"] == 0 and row["gap_violations"] == 0
    assert row["deadline_misses"] <= 2


def test_ecu_timeout_gives_the_fallback_command_with_a_degraded_status():
    """No state frames: after [hil] ecu_timeout_s the ECU sends its fallback, flagged."""
    import can

    from ecoacc_codegen.can.layout import ECU_STATUS_FALLBACK, CanLayout
    from ecoacc_codegen.hil.runner import EcuProcess, build_ecu

    config = config_from_mapping({"hil": {"ecu_timeout_s": 0.2, "realtime_period_s": 0.05}})
    ecu = EcuProcess(build_ecu(GENERATED), "dp1", "vcan0", config, FaultPlan())
    layout = CanLayout()
    bus = can.Bus(interface="socketcan", channel="vcan0")
    ecu.start()
    try:
        frames = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            msg = bus.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id == layout.command.frame_id:
                frames.append(layout.decode_command(bytes(msg.data)))
    finally:
        stats = ecu.stop()
        bus.shutdown()
    assert stats["timeouts"] == 1 and stats["fallback_frames"] >= 5
    assert frames and all(f.status & ECU_STATUS_FALLBACK for f in frames)


def test_realtime_mode_keeps_a_fixed_period():
    config = config_from_mapping({"hil": {"realtime_period_s": 0.005}})
    row = _run("dp1", config=config, realtime=True)
    assert row["mode"] == "realtime" and row["collisions"] == 0
    assert row["steps_per_second"] <= 1.05 / 0.005  # not faster than the period
    print(f"real time at 5 ms: {row['deadline_misses']} deadline misses")


def test_frames_captured_by_candump_decode_with_the_dbc(tmp_path):
    import cantools

    from ecoacc_codegen.can.e2e import frame_crc
    from ecoacc_codegen.can.layout import CanLayout
    from ecoacc_codegen.resources import dbc_path

    log = tmp_path / "candump.log"
    with log.open("w") as out:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=out)
        time.sleep(0.3)
        try:
            _run("dp1", out_dir=tmp_path)
        finally:
            dump.terminate()
            dump.wait()
    db = cantools.database.load_file(str(dbc_path()))
    e2e = CanLayout().e2e
    decoded = 0
    for line in log.read_text().splitlines():  # (timestamp) vcan0 120#0011223344556677
        frame_id, data = line.split()[2].split("#")
        msg = db.get_message_by_frame_id(int(frame_id, 16))
        payload = bytes.fromhex(data)
        msg.decode(payload)
        assert payload[0] == frame_crc(e2e[msg.name], payload)
        decoded += 1
    assert decoded == 3 * 600  # state, command and command plan per control period
    assert (tmp_path / f"hil-dp1-{CYCLE}.asc").stat().st_size > 0
    assert (tmp_path / f"hil-dp1-{CYCLE}.csv").read_text().startswith("time_s,")


def test_the_hil_command_prints_the_documented_json_keys(capsys):
    from ecoacc_codegen.cli.main import main

    assert main(["hil", "--policy", "dp1", "--cycle", "hwfet", "--json", "--uml", "never"]) == 0
    row = json.loads(capsys.readouterr().out)
    for key in (
        "km_per_kWh",
        "ratio_vs_front_pct",
        "collisions",
        "transport",
        "frames_tx",
        "frames_rx",
        "plan_steps",
        "held_steps",
        "latency_p99_ms",
        "deadline_misses",
        "dropped",
        "fallback_s",
        "sil_agreement",
    ):
        assert key in row, key
    assert row["transport"] == "socketcan:vcan0" and row["sil_agreement"]["identical_steps"] == 765
