"""One HiL run: build and start the ECU program, drive the plant over SocketCAN, compare.

The ECU is the exported C (``generated/ecu/ecu_main.c`` linked with ``libecoacc.a``), a
separate Linux process on the bus; the plant is the ordinary simulator with
:class:`.link.BusPolicy` and ``[hil] plant_substeps`` integration steps per control
period. Afterwards the same C runs in the software loop (:class:`.link.SilPolicy`) on
the same plant, and the two runs are compared step by step.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import json
import os
import select
import signal
import subprocess
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can

from ..can.layout import CanLayout
from ..config import Config
from ..cycles import load_cycle
from ..errors import EcoAccError
from ..export.cbinding import ExportedC
from ..model import build_models
from ..policies import result_row
from ..resources import build_cache_dir
from ..simulation.simulator import SimResult, simulate, simulate_front
from .link import BusPolicy, FaultPlan, LinkStats, SilPolicy

ECU_READY_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class HilRequest:
    policy: str
    cycle: str
    generated: Path
    protocol: str = "paper"
    realtime: bool = False
    faults: FaultPlan = field(default_factory=FaultPlan)
    out_dir: Path | None = None  # frame log (.asc/.blf) and trajectory CSV


def build_ecu(generated: Path) -> Path:
    """``make ecu`` of the export into a build cache of its own (rebuilt when sources change;
    never inside the export folder)."""
    folder = str(Path(generated).resolve())
    build = build_cache_dir("hil") / hashlib.sha256(folder.encode()).hexdigest()[:16]
    build.mkdir(exist_ok=True)
    with open(build / ".lock", "w") as lock:  # one make at a time per build folder
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = subprocess.run(
            ["make", "-s", "-C", str(generated), "ecu", f"BUILD={build}"],
            capture_output=True,
            text=True,
        )
    if done.returncode != 0:
        raise EcoAccError(f"building the ECU program failed:\n{done.stderr.strip()[-1500:]}")
    return build / "ecu"


class EcuProcess:
    """The ECU program as a child process: start, stop (its counters), kill, restart."""

    def __init__(self, binary: Path, policy: str, channel: str, config: Config, faults: FaultPlan):
        self.args = [
            str(binary),
            "--policy",
            policy,
            "--channel",
            channel,
            "--timeout-ms",
            str(round(config.hil.ecu_timeout_s * 1000)),
            "--fallback-period-ms",
            str(max(1, round(1000 * config.hil.realtime_period_s))),
            "--plan-steps",
            str(config.hil.plan_steps),
        ]
        if faults.delay_every:
            self.args += [
                "--delay-every",
                str(faults.delay_every),
                "--delay-ms",
                str(faults.delay_ms),
            ]
        self.proc: subprocess.Popen | None = None
        self.finished: list[dict[str, Any]] = []  # counters of every instance that stopped
        self.restarts = 0

    def start(self) -> None:
        self.proc = subprocess.Popen(
            self.args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self._wait_ready()

    def _wait_ready(self) -> None:
        """The ECU says so on stderr once its socket is bound."""
        assert self.proc is not None and self.proc.stderr is not None
        end = time.monotonic() + ECU_READY_TIMEOUT_S
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise EcoAccError(f"the ECU program exited: {self.proc.stderr.read().strip()}")
            ready, _, _ = select.select([self.proc.stderr], [], [], 0.1)
            if ready and self.proc.stderr.readline().startswith("ecu: "):
                return
        raise EcoAccError("the ECU program did not come up")

    def stop(self) -> dict[str, Any]:
        if self.proc is None:
            return {}
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=10)
        self.proc = None
        lines = [line for line in out.splitlines() if line.startswith("{")]
        stats = json.loads(lines[-1]) if lines else {}
        self.finished.append(stats)
        return stats

    def kill_and_restart(self) -> None:
        """The fault 'ECU crash': SIGKILL (no counters), then a fresh process."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.finished.append({"killed": True})
        self.restarts += 1
        self.start()


def hil_plant_config(config: Config) -> Config:
    """The config the HiL plant simulates with: ``[hil] plant_substeps`` per period."""
    return replace(
        config, simulation=replace(config.simulation, plant_substeps=config.hil.plant_substeps)
    )


def run_hil(config: Config, request: HilRequest) -> dict[str, Any]:
    """The HiL run of one policy on one cycle; the ``ecoacc hil --json`` object."""
    models = build_models(config)
    cycle = load_cycle(request.cycle)
    sim_config = hil_plant_config(config)
    layout = CanLayout()
    manifest = json.loads((request.generated / "manifest.json").read_text())
    if request.policy not in manifest["components"]:
        raise EcoAccError(f"{request.generated}: no exported policy '{request.policy}'")
    ecu = EcuProcess(
        build_ecu(request.generated), request.policy, config.hil.channel, config, request.faults
    )
    logger = _frame_logger(request, config)
    ecu.start()
    try:
        bus = can.Bus(interface="socketcan", channel=config.hil.channel)
        try:
            kill_at = request.faults.kill_at_step

            def on_step(k: int) -> None:
                if kill_at is not None and k == kill_at:
                    ecu.kill_and_restart()

            hil = config.hil
            deadline = hil.realtime_period_s if request.realtime else hil.lockstep_timeout_s
            policy = BusPolicy(
                request.policy,
                bus,
                layout,
                deadline_s=deadline,
                period_s=config.hil.realtime_period_s if request.realtime else None,
                faults=request.faults,
                listener=logger,
                on_step=on_step,
            )
            started = time.monotonic()
            run = simulate(policy, cycle, models, sim_config, request.protocol)
            elapsed = time.monotonic() - started
        finally:
            bus.shutdown()
    finally:
        ecu.stop()
        if logger is not None:
            logger.stop()
    sil_policy = SilPolicy(request.policy, _sil_step(request), layout)
    sil = simulate(sil_policy, cycle, models, sim_config, request.protocol)
    front = simulate_front(cycle, models, sim_config, request.protocol)
    if request.out_dir is not None:
        path = Path(request.out_dir) / f"hil-{request.policy}-{cycle.name}.csv"
        write_trajectory_csv(run, path, {"command_source": policy.stats.sources})
    return _report(
        run, sil, front, policy.stats, sil_policy.commands, ecu, elapsed, config, request
    )


def _sil_step(request: HilRequest):
    return ExportedC(request.generated).step_function(request.policy)


def _frame_logger(request: HilRequest, config: Config):
    if request.out_dir is None:
        return None
    out = Path(request.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"hil-{request.policy}-{request.cycle}.{config.hil.log_format}"
    return can.Logger(str(path))


def _report(
    run: SimResult,
    sil: SimResult,
    front: SimResult,
    stats: LinkStats,
    sil_commands: list[tuple[float, float]],
    ecu: EcuProcess,
    elapsed_s: float,
    config: Config,
    request: HilRequest,
) -> dict[str, Any]:
    row = result_row(run, front)
    latency = stats.latency_ms()
    ecu_counts = _sum_counts(ecu.finished)
    dropped = {f"plant_{k}": v for k, v in sorted(stats.dropped.items())}
    dropped.update({f"ecu_{k}": ecu_counts.get(k, 0) for k in ECU_DROP_KEYS})
    steps = len(stats.commands)
    row.update(
        {
            "transport": f"socketcan:{config.hil.channel}",
            "mode": "realtime" if request.realtime else "lockstep",
            "frames_tx": stats.frames_tx,
            "frames_rx": stats.frames_rx,
            "latency_median_ms": latency["median"],
            "latency_p99_ms": latency["p99"],
            "latency_max_ms": latency["max"],
            "deadline_misses": stats.deadline_misses,
            "dropped": dropped,
            "fallback_s": float(ecu_counts.get("fallback_s", 0.0))
            + stats.fallback_steps * config.simulation.time_step_s,
            "injected": dict(sorted(stats.injected.items())),
            "plan_frames": stats.plan_frames,
            "plan_steps": stats.plan_steps,
            "held_steps": stats.held_steps,
            "ecu": {"instances": ecu.finished, "restarts": ecu.restarts},
            "steps_per_second": steps / elapsed_s if elapsed_s > 0 else None,
            "sil_agreement": sil_agreement(stats.commands, sil_commands, run, sil),
        }
    )
    return row


ECU_DROP_KEYS = ("ignored_id", "wrong_length", "bad_crc", "repeated_counter", "skipped_counter")


def _sum_counts(instances: list[dict[str, Any]]) -> dict[str, float]:
    total: dict[str, float] = {}
    for stats in instances:
        for key, value in stats.items():
            if isinstance(value, int | float) and not isinstance(value, bool):
                total[key] = total.get(key, 0) + value
    return total


def sil_agreement(
    hil_commands: list[tuple[float, float]],
    sil_commands: list[tuple[float, float]],
    hil: SimResult,
    sil: SimResult,
) -> dict[str, Any]:
    """Step-by-step command difference and the km/kWh difference between HiL and SIL."""
    n = min(len(hil_commands), len(sil_commands))
    diffs = [
        max(abs(a[0] - b[0]), abs(a[1] - b[1]))
        for a, b in zip(hil_commands[:n], sil_commands[:n], strict=True)
    ]
    hil_kpk, sil_kpk = hil.metrics["km_per_kWh"], sil.metrics["km_per_kWh"]
    return {
        "steps_compared": n,
        "steps_hil": len(hil_commands),
        "steps_sil": len(sil_commands),
        "identical_steps": sum(d == 0.0 for d in diffs),
        "max_command_difference_N": max(diffs) if diffs else None,
        "km_per_kWh_hil": hil_kpk,
        "km_per_kWh_sil": sil_kpk,
        "km_per_kWh_difference_pct": 100.0 * (hil_kpk - sil_kpk) / sil_kpk if sil_kpk else None,
    }


def write_trajectory_csv(
    run: SimResult, path: Path, extra: dict[str, list[str]] | None = None
) -> Path:
    """The trajectory, one row per step; ``extra``: more columns of per-step text."""
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = extra or {}
    keys = list(run.trajectory)
    n = max(len(v) for v in run.trajectory.values())
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*keys, *extra])
        for i in range(n):
            writer.writerow(
                [
                    repr(float(run.trajectory[k][i])) if i < len(run.trajectory[k]) else ""
                    for k in keys
                ]
                + [column[i] if i < len(column) else "" for column in extra.values()]
            )
    return path


def in_uml_environment() -> dict[str, str]:
    """What the run needs inside user-mode Linux (it starts with an empty environment)."""
    return {k: v for k, v in os.environ.items() if k.startswith("ECOACC_")}
