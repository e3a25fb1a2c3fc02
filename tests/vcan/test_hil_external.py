"""External-ECU mode and the frame log formats on a real vcan0 (SocketCAN).

In external mode the shim starts no ECU: here the test starts the generated ECU program
itself, as a separate process on vcan0, and the shim is the plant in real time against
whatever answers on the bus.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from collections import Counter

import can
import cantools
import pytest
from c_harness import GENERATED

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import config_from_mapping
from ecoacc_codegen.hil.link import FaultPlan
from ecoacc_codegen.hil.runner import HilRequest, build_ecu, ecu_command, run_hil
from ecoacc_codegen.resources import dbc_path

CYCLE = "us06"  # 600 control periods
STEPS = 600
# a short control period: the real-time run of the whole cycle takes seconds, not minutes
PERIOD_S = 0.02


def test_external_mode_drives_the_ecu_program_started_on_its_own():
    config = config_from_mapping({"hil": {"realtime_period_s": PERIOD_S}})
    command = ecu_command(build_ecu(GENERATED), "dp1", "vcan0", config)
    ecu = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert ecu.stderr.readline().startswith("ecu: dp1 on vcan0")
        row = run_hil(config, HilRequest("dp1", CYCLE, GENERATED, ecu="external"))
    finally:
        ecu.send_signal(signal.SIGTERM)
        out, _ = ecu.communicate(timeout=10)
    counters = json.loads(out.splitlines()[-1])
    assert row["ecu"] == {"mode": "external", "waited_frames": 0}
    assert row["mode"] == "realtime" and row["transport"] == "socketcan:vcan0"
    assert not any(key.startswith("ecu_") for key in row["dropped"])
    assert row["collisions"] == 0 and row["gap_violations"] == 0
    agreement = row["sil_agreement"]
    assert agreement["steps_hil"] == agreement["steps_sil"] == STEPS
    # the ECU (its own counters) accepted every state frame the plant sent, one step each
    assert counters["rx_frames"] == counters["steps"] == row["frames_tx"] == STEPS
    for key in ("bad_crc", "repeated_counter", "skipped_counter", "wrong_length"):
        assert counters[key] == 0, key
    # the plant read commands and plans the ECU sent (not its last plan, sent after the end)
    assert row["frames_rx"] < counters["tx_frames"]
    assert counters["tx_frames"] - counters["fallback_frames"] == 2 * STEPS
    misses = row["deadline_misses"]
    assert row["plan_steps"] + row["held_steps"] == misses
    if misses == 0:  # every command arrived within its period: the software loop's
        assert agreement["identical_steps"] == STEPS
        assert agreement["km_per_kWh_difference_pct"] == 0.0
    print(
        f"external mode, {1000 * PERIOD_S:.0f} ms period: {misses} deadline misses, latency "
        f"median {row['latency_median_ms']:.3f} ms, p99 {row['latency_p99_ms']:.3f} ms, max "
        f"{row['latency_max_ms']:.3f} ms; SIL {agreement['identical_steps']}/{STEPS} identical"
    )


def test_external_mode_without_an_ecu_fails_clearly(tmp_path, capsys):
    config = tmp_path / "hil.toml"
    config.write_text("[hil]\nexternal_wait_s = 0.5\nrealtime_period_s = 0.1\n")
    status = main(
        ["hil", "--config", str(config), "--ecu", "external", "--cycle", CYCLE, "--uml", "never"]
    )
    err = capsys.readouterr().err
    assert status == 2
    assert "no valid EcoAccCommand on socketcan/vcan0 within 0.5 s: is the ECU running?" in err


def test_external_mode_waits_for_an_ecu_that_comes_up_late(tmp_path):
    """States go out every period until the ECU answers; the waiting is no deadline miss."""
    config = config_from_mapping({"hil": {"realtime_period_s": PERIOD_S, "external_wait_s": 30.0}})
    command = ecu_command(build_ecu(GENERATED), "dp2", "vcan0", config, FaultPlan())
    listener = can.Bus(interface="socketcan", channel="vcan0")
    try:
        # the ECU starts once the plant's first state frame is on the bus
        ecu = None

        def start_ecu_on_first_state() -> None:
            nonlocal ecu
            while (msg := listener.recv(timeout=10)) is not None:
                if msg.arbitration_id == 0x120:
                    ecu = subprocess.Popen(
                        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
                    )
                    return

        starter = threading.Thread(target=start_ecu_on_first_state)
        starter.start()
        row = run_hil(config, HilRequest("dp2", CYCLE, GENERATED, ecu="external"))
        starter.join()
    finally:
        listener.shutdown()
        if ecu is not None:
            ecu.send_signal(signal.SIGTERM)
            ecu.communicate(timeout=10)
    assert ecu is not None
    assert row["ecu"]["waited_frames"] >= 1
    assert row["sil_agreement"]["steps_hil"] == STEPS and row["collisions"] == 0
    assert row["frames_tx"] == STEPS + row["ecu"]["waited_frames"]


@pytest.mark.parametrize("log_format", ["asc", "blf", "mf4"])
def test_each_frame_log_format_reads_back_and_decodes_with_the_dbc(log_format, tmp_path):
    config = config_from_mapping({"hil": {"log_format": log_format}})
    row = run_hil(config, HilRequest("dp1", CYCLE, GENERATED, out_dir=tmp_path))
    db = cantools.database.load_file(str(dbc_path()))
    frames = list(can.LogReader(tmp_path / f"hil-dp1-{CYCLE}.{log_format}"))
    ids = Counter()
    for msg in frames:
        db.decode_message(msg.arbitration_id, bytes(msg.data))
        ids[(db.get_message_by_frame_id(msg.arbitration_id).name, msg.is_rx)] += 1
    assert len(frames) == row["frames_tx"] + row["frames_rx"]
    assert ids == {
        ("EcoAccState", False): STEPS,
        ("EcoAccCommand", True): STEPS,
        ("EcoAccCommandPlan", True): row["plan_frames"],
    }
