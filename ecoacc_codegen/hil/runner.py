"""One HiL run: build and start the ECU program, drive the plant over CAN, compare.

The plant is the ordinary simulator with :class:`.link.BusPolicy` and ``[hil]
plant_substeps`` integration steps per control period, on any python-can bus (``[hil]
interface``, ``channel``, ``bitrate``). The ECU is either

- ``process`` (the default): the exported C (``generated/ecu/ecu_main.c`` linked with
  ``libecoacc.a``) as a child process on SocketCAN, started and stopped here, lock-step or
  real time; or
- ``external``: whatever controller answers on the bus (a rapid-prototyping ECU, or the
  generated ECU program started separately); the plant runs in real time at ``[hil]
  realtime_period_s`` and waits at most ``[hil] external_wait_s`` for the first valid
  command.

Afterwards, where the policy is known, the same C runs in the software loop
(:class:`.link.SilPolicy`) on the same plant, and the two runs are compared step by step.
"""

from __future__ import annotations

import csv
import fcntl
import hashlib
import importlib.util
import json
import os
import re
import select
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can

from ..can.layout import CanLayout
from ..config import Config, HilConfig
from ..cycles import load_cycle
from ..errors import EcoAccError
from ..model import build_models
from ..policies import result_row
from ..resources import build_cache_dir
from ..scenarios.runner import ScenarioRun
from ..simulation.simulator import SimResult, simulate, simulate_front
from ..verify.cbinding import ExportedC
from .link import BusPolicy, FaultPlan, SilPolicy

ECU_READY_TIMEOUT_S = 10.0
#: ``--ecu``: the shim starts the generated ECU program, or a controller on the bus answers
ECU_MODES = ("process", "external")
#: python-can interfaces that take no bit rate (the bus is set up outside, or has none)
BITRATE_IGNORED = frozenset({"socketcan", "virtual", "socketcand", "udp_multicast"})


@dataclass(frozen=True)
class HilRequest:
    policy: str | None  # None: an external controller not known to the export (no SIL run)
    cycle: str
    generated: Path
    protocol: str = "paper"
    realtime: bool = False
    faults: FaultPlan = field(default_factory=FaultPlan)
    out_dir: Path | None = None  # frame log (.asc/.blf/.mf4) and trajectory CSV
    ecu: str = "process"  # ECU_MODES


def check_bus_config(hil: HilConfig) -> None:
    """The ``[hil]`` interface and channel, checked before anything starts."""
    if hil.interface not in can.VALID_INTERFACES:
        raise EcoAccError(
            f"[hil] interface '{hil.interface}' is not a python-can interface (known: "
            f"{', '.join(sorted(can.VALID_INTERFACES))})"
        )
    if hil.interface == "socketcan" and len(hil.channel) >= 16:
        raise EcoAccError(
            f"[hil] channel '{hil.channel}': a SocketCAN interface name has at most 15 characters"
        )


def check_ecu_mode(ecu: str, hil: HilConfig, faults: FaultPlan) -> None:
    """What each ``--ecu`` mode can do on this bus."""
    if ecu not in ECU_MODES:
        raise EcoAccError(f"--ecu: '{ecu}' is not one of {', '.join(ECU_MODES)}")
    if ecu == "process" and hil.interface != "socketcan":
        raise EcoAccError(
            f"--ecu process starts the generated ECU program, which talks Linux SocketCAN "
            f"only, so it cannot run on interface {hil.interface}: start the controller on "
            f"that bus yourself and run the shim with --ecu external"
        )
    if ecu == "external":
        asked = [
            name
            for name, on in (("delay", faults.delay_every), ("kill", faults.kill_at_step))
            if on
        ]
        if asked:
            raise EcoAccError(
                f"--inject {', '.join(asked)}: faults inside the ECU program need --ecu process "
                "(an external ECU is not ours to delay or kill)"
            )


def bus_arguments(hil: HilConfig) -> dict[str, Any]:
    """The keyword arguments of ``can.Bus`` for ``[hil]``: the bit rate only where the
    interface sets one."""
    kwargs: dict[str, Any] = {"interface": hil.interface, "channel": hil.channel}
    if hil.interface not in BITRATE_IGNORED:
        kwargs["bitrate"] = hil.bitrate
    return kwargs


def open_bus(hil: HilConfig) -> can.BusABC:
    """The plant shim's bus (one error line if the interface or its driver is missing)."""
    check_bus_config(hil)
    try:
        return can.Bus(**bus_arguments(hil))
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise EcoAccError(f"cannot open the CAN bus {hil.interface}/{hil.channel}: {exc}") from None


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


def ecu_command(
    binary: Path, policy: str, channel: str, config: Config, faults: FaultPlan | None = None
) -> list[str]:
    """The ECU program's command line for ``[hil]`` (also for starting it by hand, as the
    controller of ``--ecu external``)."""
    args = [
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
    if faults is not None and faults.delay_every:
        args += ["--delay-every", str(faults.delay_every), "--delay-ms", str(faults.delay_ms)]
    return args


class EcuProcess:
    """The ECU program as a child process: start, stop (its counters), kill, restart."""

    def __init__(self, binary: Path, policy: str, channel: str, config: Config, faults: FaultPlan):
        self.args = ecu_command(binary, policy, channel, config, faults)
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


def run_name(policy: str | None) -> str:
    """The run's policy name in reports and file names (``external``: not known)."""
    return policy if policy is not None else "external"


def run_file_stem(policy: str | None, cycle_name: str) -> str:
    """``hil-POLICY-CYCLE``: the name of a run's files (result JSON, trajectory CSV, frame
    log); in the cycle's name (a user file's stem) every character but letters, digits and
    ``._+-`` becomes ``_``."""
    return f"hil-{run_name(policy)}-{_FILE_UNSAFE.sub('_', cycle_name)}"


_FILE_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")


def check_request(config: Config, request: HilRequest) -> None:
    """The bus, the ECU mode and the exported policy of one run, checked before it starts."""
    check_bus_config(config.hil)
    check_ecu_mode(request.ecu, config.hil, request.faults)
    if request.policy is None and request.ecu != "external":
        raise EcoAccError("a HiL run that starts the ECU program needs the policy it runs")
    if request.policy is not None:
        manifest = json.loads((request.generated / "manifest.json").read_text())
        if request.policy not in manifest["components"]:
            raise EcoAccError(f"{request.generated}: no exported policy '{request.policy}'")


@dataclass
class BusSession:
    """One run's controller behind the bus, its ECU process (if started) and the time the
    plant loop took."""

    policy: BusPolicy
    ecu: EcuProcess | None
    elapsed_s: float = 0.0


@contextmanager
def bus_session(config: Config, request: HilRequest, run_label: str) -> Iterator[BusSession]:
    """The ECU started (``--ecu process``), the bus opened and the plant's
    :class:`.link.BusPolicy` made; afterwards the bus closed, the ECU stopped (its
    counters kept) and the frame log written. ``run_label`` names the run's files."""
    hil = config.hil
    external = request.ecu == "external"
    ecu = None
    if not external:
        assert request.policy is not None
        binary = build_ecu(request.generated)
        ecu = EcuProcess(binary, request.policy, hil.channel, config, request.faults)
    realtime = request.realtime or external
    logger = _frame_logger(request, run_label, config)
    try:
        if ecu is not None:
            ecu.start()
        bus = open_bus(hil)
        try:
            kill_at = request.faults.kill_at_step

            def on_step(k: int) -> None:
                if ecu is not None and kill_at is not None and k == kill_at:
                    ecu.kill_and_restart()

            policy = BusPolicy(
                run_name(request.policy),
                bus,
                CanLayout(),
                deadline_s=hil.realtime_period_s if realtime else hil.lockstep_timeout_s,
                period_s=hil.realtime_period_s if realtime else None,
                faults=request.faults,
                listener=logger,
                on_step=on_step,
                first_command_wait_s=hil.external_wait_s if external else None,
                bus_name=f"{hil.interface}/{hil.channel}",
            )
            session = BusSession(policy, ecu)
            started = time.monotonic()
            yield session
            session.elapsed_s = time.monotonic() - started
        finally:
            bus.shutdown()
    finally:
        if ecu is not None:
            ecu.stop()
        if logger is not None:
            logger.write()


def run_hil(config: Config, request: HilRequest) -> dict[str, Any]:
    """The HiL run of one policy on one cycle; the ``ecoacc hil --json`` object."""
    check_request(config, request)
    models = build_models(config)
    cycle = load_cycle(request.cycle)
    sim_config = hil_plant_config(config)
    with bus_session(config, request, cycle.name) as session:
        run = simulate(session.policy, cycle, models, sim_config, request.protocol)
    policy, layout = session.policy, session.policy.layout
    sil_policy = sil = None
    if request.policy is not None:
        sil_policy = SilPolicy(request.policy, _sil_step(request), layout)
        sil = simulate(sil_policy, cycle, models, sim_config, request.protocol)
    front = simulate_front(cycle, models, sim_config, request.protocol)
    if request.out_dir is not None:
        path = Path(request.out_dir) / f"{run_file_stem(request.policy, cycle.name)}.csv"
        write_trajectory_csv(run, path, {"command_source": policy.stats.sources})
    row = result_row(run, front)
    row.update(link_report(session, config, request))
    if sil is not None and sil_policy is not None:
        row["sil_agreement"] = sil_agreement(policy.stats.commands, sil_policy.commands, run, sil)
    else:
        row["sil_agreement"] = None
        row["sil_note"] = NO_SIL_NOTE
    return row


#: Why a run against an external controller not named has no software-loop comparison.
NO_SIL_NOTE = (
    "no --policy named: the controller on the bus is not known to the export, so "
    "there is no software-loop run to agree with"
)


def _sil_step(request: HilRequest):
    return ExportedC(request.generated).step_function(request.policy)


class FrameLog:
    """Every frame the plant sends and reads, kept in memory during the run and written
    afterwards (so no writer's cost falls inside the timed loop) in ``[hil] log_format``
    through python-can's writer: ``.asc``/``.blf`` (Vector), ``.mf4`` (ASAM MDF 4, asammdf)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.frames: list[can.Message] = []

    def __call__(self, msg: can.Message) -> None:
        self.frames.append(msg)

    def write(self) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        writer = can.Logger(str(self.path))
        try:
            for msg in self.frames:
                writer(msg)
        finally:
            writer.stop()
        return self.path


def _frame_logger(request: HilRequest, cycle_name: str, config: Config) -> FrameLog | None:
    if request.out_dir is None:
        return None
    if config.hil.log_format == "mf4" and importlib.util.find_spec("asammdf") is None:
        raise EcoAccError("[hil] log_format mf4 needs asammdf (pip install asammdf)")
    name = f"{run_file_stem(request.policy, cycle_name)}.{config.hil.log_format}"
    return FrameLog(Path(request.out_dir) / name)


def link_report(session: BusSession, config: Config, request: HilRequest) -> dict[str, Any]:
    """What the bus and the ECU did in one run: frames, latency, deadline misses, drops,
    fallback time, injected faults, plans, the ECU's counters."""
    stats, ecu = session.policy.stats, session.ecu
    latency = stats.latency_ms()
    ecu_counts = _sum_counts(ecu.finished) if ecu is not None else {}
    dropped = {f"plant_{k}": v for k, v in sorted(stats.dropped.items())}
    if ecu is not None:  # an external ECU's own counters are not ours to read
        dropped.update({f"ecu_{k}": ecu_counts.get(k, 0) for k in ECU_DROP_KEYS})
    steps = len(stats.commands)
    if ecu is not None:
        ecu_row: dict[str, Any] = {
            "mode": "process",
            "instances": ecu.finished,
            "restarts": ecu.restarts,
        }
    else:
        ecu_row = {"mode": "external", "waited_frames": stats.wait_frames}
    hil = config.hil
    elapsed_s = session.elapsed_s
    return {
        "transport": f"{hil.interface}:{hil.channel}",
        "mode": "realtime" if request.realtime or ecu is None else "lockstep",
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
        "ecu": ecu_row,
        "steps_per_second": steps / elapsed_s if elapsed_s > 0 else None,
    }


#: the ECU's counts of the frames it did not use (its E2E Profile 1 check's statuses included)
ECU_DROP_KEYS = (
    "ignored_id",
    "wrong_length",
    "bad_crc",
    "repeated_counter",
    "skipped_counter",
    "sync_frames",
)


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
    run: SimResult | ScenarioRun, path: Path, extra: dict[str, list[str]] | None = None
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
