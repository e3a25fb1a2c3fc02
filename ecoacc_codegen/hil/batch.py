"""HiL runs of several policies and cycles in one go (one user-mode Linux boot where needed).

Where the bus is SocketCAN on a ``vcan`` channel and the kernel has no SocketCAN, the batch
runs inside user-mode Linux (every other python-can interface runs on the host): the request
(the config as TOML and the batch) is written to a file on the shared file system, the
guest (:mod:`.guest`) runs it there with a real ``vcan0`` and writes one result file per
run, which the host reads back.
"""

from __future__ import annotations

import json
import sys
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..config import Config, config_from_mapping, config_to_toml
from ..cycles import DriveCycle, cycle_spec, load_cycle
from ..errors import EcoAccError
from ..export.components import step_policies
from ..fileio import write_json_atomic
from ..scenarios.spec import Scenario, load_scenario, scenario_file
from ..simulation.trip import warn_trip_end
from .link import FaultPlan
from .runner import (
    HilRequest,
    build_ecu,
    check_bus_config,
    check_ecu_mode,
    in_uml_environment,
    run_file_stem,
    run_hil,
)
from .scenario import run_hil_scenario
from .uml import interface_exists, kernel_has_can, run_in_uml, want_uml

#: The environment variable that hands the guest its request file.
REQUEST_ENV = "ECOACC_HIL_REQUEST"


@dataclass(frozen=True)
class HilBatch:
    """Every policy on every cycle and every scenario, with the same options.

    With ``ecu="external"`` the policies name the controller on the bus for the SIL
    comparison; none (an empty tuple) runs the plant against an unknown controller."""

    policies: tuple[str, ...]
    cycles: tuple[str, ...]  # built-in names or CSV paths (cycles.load_cycle)
    generated: Path = Path("generated")
    protocol: str = "paper"
    realtime: bool = False
    faults: str | None = None  # the --inject text (FaultPlan.parse)
    out_dir: Path | None = None  # hil-POLICY-CYCLE.json, frame logs, trajectory CSVs
    uml: str = "auto"  # auto: only SocketCAN vcan where the kernel has none; always; never
    ecu: str = "process"  # process: the shim starts the ECU program; external: it is on the bus
    scenarios: tuple[str, ...] = ()  # scenario files or shipped scenarios' stems

    def run_policies(self) -> tuple[str | None, ...]:
        """The policy of each run (None: an external controller, not named)."""
        return self.policies if self.policies else (None,)


def hil_unavailable(channel: str, interface: str = "socketcan") -> str | None:
    """Why no HiL run is possible here (None: it is, natively or in user-mode Linux)."""
    try:
        in_uml = want_uml("auto", interface, channel)
    except EcoAccError as exc:
        return str(exc).splitlines()[0]
    if interface != "socketcan":
        return f"the generated ECU program runs on SocketCAN only, not on {interface}"
    if not in_uml and kernel_has_can() and not interface_exists(channel):
        return f"no {channel} interface (ip link add dev {channel} type vcan)"
    return None


def check_batch(batch: HilBatch, config: Config | None = None) -> list[DriveCycle]:
    """The policies, cycles, scenarios, faults and bus asked for, checked before any ECU or
    UML starts; the cycles, loaded."""
    manifest_path = Path(batch.generated) / "manifest.json"
    if not manifest_path.is_file():
        raise EcoAccError(f"{batch.generated}: no export here (run ecoacc-export)")
    exported = step_policies(json.loads(manifest_path.read_text(encoding="utf-8")))
    if not (batch.cycles or batch.scenarios) or not (batch.policies or batch.ecu == "external"):
        raise EcoAccError("a HiL batch needs at least one policy and one cycle or scenario")
    for policy in batch.policies:
        if policy not in exported:
            raise EcoAccError(f"{batch.generated}: no exported policy '{policy}'")
    if batch.scenarios and batch.protocol != "paper":
        raise EcoAccError(
            f"--protocol {batch.protocol} is for cycles: a scenario ends with its trace"
        )
    cycles = [load_cycle(spec) for spec in batch.cycles]
    scenarios = batch_scenarios(batch)
    names = [c.name for c in cycles] + [s.name for s in scenarios]
    _check_distinct_names((*batch.cycles, *batch.scenarios), names)
    faults = FaultPlan.parse(batch.faults)
    if config is not None:
        check_bus_config(config.hil)
        check_ecu_mode(batch.ecu, config.hil, faults)
        for scenario in scenarios:  # a delay off the control grid
            scenario.delay_steps(config.simulation.time_step_s)
    return cycles


def batch_scenarios(batch: HilBatch) -> list[Scenario]:
    """The batch's scenarios, loaded and checked (one line for a bad or missing file)."""
    return [load_scenario(scenario_file(spec)) for spec in batch.scenarios]


def _check_distinct_names(specs: tuple[str, ...], names: list[str]) -> None:
    """Each cycle's (or scenario's) files are named after it: two of one name would share
    them."""
    seen: dict[str, str] = {}
    for spec, name in zip(specs, names, strict=True):
        stem = run_file_stem(None, name)
        if stem in seen:
            raise EcoAccError(
                f"'{seen[stem]}' and '{spec}' are both named '{name}' (a HiL "
                "run's files are named after its cycle or scenario): give each once, user "
                "files under different names"
            )
        seen[stem] = spec


def runs_in_uml(config: Config, batch: HilBatch) -> bool:
    """Whether the batch runs inside user-mode Linux (``--uml`` and the bus)."""
    hil = config.hil
    in_uml = want_uml(batch.uml, hil.interface, hil.channel)
    if in_uml and batch.ecu == "external" and batch.uml == "auto":
        raise EcoAccError(
            f"--ecu external: this kernel has no SocketCAN, and the {hil.channel} that "
            "user-mode Linux would make has no ECU on it. Run the shim where the controller's "
            "bus is (--interface pcan, vector, kvaser, ...; socketcan where the kernel has CAN)"
        )
    return in_uml


def run_hil_batch(
    config: Config, batch: HilBatch, on_row: Callable[[dict[str, Any]], None] | None = None
) -> list[dict[str, Any]]:
    """Every policy x cycle of ``batch``: the ``ecoacc hil --json`` objects, in order."""
    cycles = check_batch(batch, config)
    scenarios = batch_scenarios(batch)
    if runs_in_uml(config, batch):
        if batch.ecu == "process":
            build_ecu(Path(batch.generated))  # faster on the host; the guest reuses it
        if batch.protocol == "trip":  # the guest's log is not shown: say it here
            for cycle in cycles:
                warn_trip_end(cycle, config.simulation.trip_end_decel_mps2)
        rows = _run_in_uml(config, batch, cycles, scenarios)
        for row in rows:
            if on_row is not None:
                on_row(row)
        return rows
    faults = FaultPlan.parse(batch.faults)
    rows = []
    for policy in batch.run_policies():
        runs: list[tuple[str, Scenario | None]] = [(c, None) for c in batch.cycles]
        runs += [(s.source, s) for s in scenarios]
        for cycle, scenario in runs:
            request = HilRequest(
                policy=policy,
                cycle=cycle,
                generated=Path(batch.generated),
                protocol=batch.protocol,
                realtime=batch.realtime,
                faults=faults,
                out_dir=batch.out_dir,
                ecu=batch.ecu,
            )
            if scenario is None:
                row = run_hil(config, request)
            else:
                row = run_hil_scenario(config, request, scenario)
            if batch.out_dir is not None:
                write_json_atomic(Path(batch.out_dir) / result_name(policy, run_label(row)), row)
            rows.append(row)
            if on_row is not None:
                on_row(row)
    return rows


def run_label(row: dict[str, Any]) -> str:
    """The cycle's or the scenario's name a row belongs to (its files are named after it)."""
    return row["scenario"] if "scenario" in row else row["cycle"]


def result_name(policy: str | None, cycle_name: str) -> str:
    """The result file of one run, named after the policy and the cycle's name."""
    return f"{run_file_stem(policy, cycle_name)}.json"


def _run_in_uml(
    config: Config, batch: HilBatch, cycles: list[DriveCycle], scenarios: list[Scenario]
) -> list[dict[str, Any]]:
    """The same batch inside user-mode Linux, with a real vcan0."""
    with tempfile.TemporaryDirectory(prefix="ecoacc-hil-") as tmp:
        rows_dir = Path(tmp) / "rows"
        guest_batch = {
            **asdict(batch),
            "cycles": [cycle_spec(cycle) for cycle in cycles],  # user files: absolute paths
            "scenarios": [str(Path(s.source).resolve()) for s in scenarios],
            "generated": str(Path(batch.generated).resolve()),
            "out_dir": str(Path(batch.out_dir).resolve()) if batch.out_dir else None,
            "uml": "never",
        }
        request = Path(tmp) / "request.json"
        request.write_text(
            json.dumps(
                {"config_toml": config_to_toml(config), "batch": guest_batch, "rows": str(rows_dir)}
            ),
            encoding="utf-8",
        )
        env = {**in_uml_environment(), REQUEST_ENV: str(request)}
        command = [sys.executable, "-m", "ecoacc_codegen.hil.guest"]
        result = run_in_uml(command, cwd=Path.cwd(), env=env, channel=config.hil.channel)
        if result.returncode != 0:
            raise EcoAccError(
                f"the HiL batch in user-mode Linux failed (status {result.returncode}):\n"
                + "\n".join(result.output.splitlines()[-20:])
            )
        labels = [c.name for c in cycles] + [s.name for s in scenarios]
        return [
            json.loads((rows_dir / result_name(p, label)).read_text(encoding="utf-8"))
            for p in batch.run_policies()
            for label in labels
        ]


def run_guest_request(path: Path) -> None:
    """The guest's side of :func:`_run_in_uml`: run the batch, write each row to a file."""
    request = json.loads(Path(path).read_text(encoding="utf-8"))
    config = config_from_mapping(tomllib.loads(request["config_toml"]), source="HiL request")
    fields = dict(request["batch"])
    for key in ("policies", "cycles", "scenarios"):
        fields[key] = tuple(fields[key])
    fields["generated"] = Path(fields["generated"])
    fields["out_dir"] = Path(fields["out_dir"]) if fields["out_dir"] else None
    rows_dir = Path(request["rows"])
    for row in run_hil_batch(config, HilBatch(**fields)):
        write_json_atomic(rows_dir / result_name(row["policy"], run_label(row)), row)
