"""A scenario over CAN: the scenario runner's loop with the controller behind the bus.

The plant side is :func:`..scenarios.runner.run_scenario` itself (the same timeline of
events, measurement, delays and metrics as ``ecoacc scenario run``), with
:class:`.link.BusPolicy` as the controller: each step's measured gap and front speed and
the target's validity go out in the EcoAccState frame (``Valid`` = 0 in a dropout or with no
car ahead), the ECU's command comes back. The plant integrates at ``[simulation]
plant_substeps``, as the scenario runner does, so the HiL run and the software loop differ
by the bus only.

Afterwards the same exported C step runs twice in the software loop on the same scenario:
on the values the bus carries (:class:`.link.SilPolicy`: state and command quantised to the
frames' signal resolution; the HiL run must give the same commands) and on the unquantised
values (:class:`..scenarios.suite.CStepPolicy`, the ``(C)`` row of ``ecoacc scenario run
--c-export``); the differences to the latter are the CAN quantisation's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..model import build_models
from ..scenarios.runner import ScenarioRun, run_scenario
from ..scenarios.spec import Scenario
from ..scenarios.suite import CStepPolicy
from ..simulation.policy import Action, MotorBrake, Observation
from ..verify.cbinding import ExportedC
from .link import SilPolicy
from .runner import (
    NO_SIL_NOTE,
    HilRequest,
    bus_session,
    check_request,
    link_report,
    run_file_stem,
    write_trajectory_csv,
)

#: The trajectory columns compared between the HiL run and the software loop.
COMPARED_TRAJECTORY = ("speed_mps", "gap_m")


class RecordedCommands:
    """A controller that takes the validity flag, its commands kept per step."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.name = inner, inner.name
        self.commands: list[tuple[float, float]] = []

    def reset(self) -> None:
        self.inner.reset()
        self.commands = []

    def act_measured(self, obs: Observation, valid: bool) -> Action:
        command = self.inner.act_measured(obs, valid)
        assert isinstance(command, MotorBrake)
        self.commands.append((command.motor_force_N, command.brake_force_N))
        return command


def run_hil_scenario(config: Config, request: HilRequest, scenario: Scenario) -> dict[str, Any]:
    """One policy through one scenario over the bus; the ``ecoacc hil --scenario --json``
    object: the scenario figures of ``ecoacc scenario run``, the link's, and the agreement
    with the software loop."""
    check_request(config, request)
    models = build_models(config)
    with bus_session(config, request, scenario.name) as session:
        hil = run_scenario(session.policy, scenario, models, config, runner="hil")
    if request.out_dir is not None:
        path = Path(request.out_dir) / f"{run_file_stem(request.policy, scenario.name)}.csv"
        write_trajectory_csv(hil, path, {"command_source": session.policy.stats.sources})
    row: dict[str, Any] = {
        "scenario": scenario.name,
        "policy": session.policy.name,
        "runner": "hil",
        **hil.metrics,
    }
    row.update(link_report(session, config, request))
    if request.policy is None:
        row["sil_agreement"] = None
        row["sil_note"] = NO_SIL_NOTE
        return row
    step = ExportedC(request.generated).step_function(request.policy)
    on_bus = SilPolicy(request.policy, step, session.policy.layout)
    sil_bus = run_scenario(on_bus, scenario, models, config, runner="sil-bus")
    exact = RecordedCommands(CStepPolicy(request.policy, step))
    sil = run_scenario(exact, scenario, models, config, runner="c")
    hil_commands = session.policy.stats.commands
    row["sil_agreement"] = {
        "bus_values": command_agreement(hil_commands, on_bus.commands, hil, sil_bus),
        "exact_values": command_agreement(hil_commands, exact.commands, hil, sil),
        "sil": {k: sil.metrics[k] for k in SIL_FIGURES},
    }
    return row


#: The software loop's figures reported beside the HiL run's.
SIL_FIGURES = ("collision", "collision_time_s", "min_ttc_s", "min_time_gap_s", "min_gap_m")


def command_agreement(
    hil_commands: list[tuple[float, float]],
    sil_commands: list[tuple[float, float]],
    hil: ScenarioRun,
    sil: ScenarioRun,
) -> dict[str, Any]:
    """Step by step: how many commands are identical, the largest command difference (the
    larger of motor and brake force) and the largest difference of speed and gap."""
    n = min(len(hil_commands), len(sil_commands))
    a, b = np.asarray(hil_commands[:n]), np.asarray(sil_commands[:n])
    diffs = np.max(np.abs(a - b), axis=1) if n else np.zeros(0)
    out: dict[str, Any] = {
        "steps_compared": n,
        "steps_hil": len(hil_commands),
        "steps_sil": len(sil_commands),
        "identical_steps": int(np.sum(diffs == 0.0)),
        "max_command_difference_N": float(diffs.max()) if n else None,
    }
    for key in COMPARED_TRAJECTORY:
        x, y = hil.trajectory[key], sil.trajectory[key]
        m = min(x.size, y.size)
        both = np.isfinite(x[:m]) & np.isfinite(y[:m])
        unit = key.rsplit("_", 1)[1]
        diff = np.abs(x[:m] - y[:m])[both]
        out[f"max_{key.rsplit('_', 1)[0]}_difference_{unit}"] = (
            float(diff.max()) if diff.size else None
        )
    return out


# --- output ----------------------------------------------------------------------

AGREEMENT_COLUMNS = (
    "scenario",
    "policy",
    "collision HiL / SIL",
    "min TTC HiL / SIL [s]",
    "identical commands (bus values)",
    "max ΔF vs exact C [N]",
    "max Δv vs exact C [m/s]",
)


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def agreement_cells(row: dict[str, Any]) -> list[str]:
    """One HiL scenario row in :data:`AGREEMENT_COLUMNS`' order."""
    agreement = row["sil_agreement"]
    yes_no = {True: "yes", False: "no"}
    if agreement is None:
        sil = {"collision": None, "min_ttc_s": None}
        bus = exact = {}
    else:
        sil, bus, exact = agreement["sil"], agreement["bus_values"], agreement["exact_values"]
    difference = exact.get("max_command_difference_N")
    speed = exact.get("max_speed_difference_mps")
    return [
        row["scenario"],
        row["policy"],
        f"{yes_no[row['collision']]} / {yes_no.get(sil['collision'], '-')}",
        f"{_seconds(row['min_ttc_s'])} / {_seconds(sil['min_ttc_s'])}",
        f"{bus['identical_steps']}/{bus['steps_compared']}" if bus else "-",
        "-" if difference is None else f"{difference:.2f}",
        "-" if speed is None else f"{speed:.2g}",
    ]


def agreement_table(rows: list[dict[str, Any]]) -> str:
    """HiL against the software loop, one Markdown row per scenario run."""
    lines = [
        "| " + " | ".join(AGREEMENT_COLUMNS) + " |",
        "| " + " | ".join(["---"] * len(AGREEMENT_COLUMNS)) + " |",
    ]
    lines += ["| " + " | ".join(agreement_cells(row)) + " |" for row in rows]
    return "\n".join(lines)
