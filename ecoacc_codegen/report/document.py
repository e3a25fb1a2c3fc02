"""``report.md``: the paper's comparison and everything behind it, from the result files.

Every number in a table is a :class:`~.ledger.Cell` cited from a JSON result file; the figures
are drawn from ``trajectories.npz``, the DP table and the artefacts' metrics files.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from ..config import Config, load_config
from ..errors import EcoAccError
from ..fileio import write_json_atomic, write_text_atomic
from ..paper import paper_results_path
from ..policies import REGISTRY, PolicyKind, names_of, policy_names
from ..provenance import file_sha256
from ..resources import data_dir
from ..scenarios.suite import run_label, verdict_text
from . import figures
from .ledger import Cell, Ledger, pointer

PROTOCOLS = ("paper", "trip")
CYCLE_TITLES = {"hwfet": "HWFET", "us06": "US06", "wltc3b": "WLTC class 3b"}
#: ``pipeline.json``: the pipeline's stage keys and what the report needs to know of the run.
STATE_FILE = "pipeline.json"
#: Every row of the paper's comparison, in the report's order.
ALL_POLICIES = tuple(policy_names())
HEADLINE_FIGURE = "cycle_us06.png"
#: What ``ecoacc rl study`` writes; the report reads it from the folder's subfolders.
RL_STUDY_FILE = "rl_study.json"
RL_STUDY_FIGURE = "rl_study.png"
#: ``ecoacc rl study --summary``'s committed file: the seed studies of the shipped models,
#: read where no study folder of the run's models is beside the results.
SEED_SUMMARY = "rl_seeds.json"
#: What ``ecoacc study gap-window`` writes; the report reads it from the folder's subfolders.
GAP_WINDOW_FILE = "gap_window.json"
#: The main job's scenario suite, a folder of the results (written by the pipeline).
SCENARIOS_DIR = "scenarios"
GAP_WINDOW_FIGURE = "gap_window.png"


#: How the oracle priced its moves (``[oracle] energy``), as the report says it.
ORACLE_PRICING = {
    "controller": "The oracle prices its moves with the controller model, as the DP "
    "controllers do (`[oracle] energy`); on a trip that ends behind a stopped car it may "
    "be no bound (docs/studies/oracle_bound.md).",
    "plant": "The oracle prices its moves as the plant charges them, by the motor map "
    '(`[oracle] energy = "plant"`).',
}


class Report:
    """Builds the sections of one results folder."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.ledger = Ledger(folder)
        state_path = folder / STATE_FILE
        if not state_path.is_file():
            raise EcoAccError(f"{folder}: no {STATE_FILE} (run 'ecoacc pipeline --out {folder}')")
        self.state = self.ledger.load(STATE_FILE)
        self.paper = str(paper_results_path())
        self.rows = self.ledger.load("results.json")
        self.index = {(r["policy"], r["cycle"], r["protocol"]): i for i, r in enumerate(self.rows)}
        self.cycles = list(self.state["cycles"])
        self.policies = [p for p in ALL_POLICIES if any(k[0] == p for k in self.index)]
        self.files_used: list[Path] = []
        self.rl_studies = self._rl_studies()

    # --- cells --------------------------------------------------------------------------

    def result(self, policy: str, cycle: str, protocol: str, key: str, fmt: str) -> Cell:
        i = self.index.get((policy, cycle, protocol))
        if i is None:
            return Cell("-")
        return self.ledger.num("results.json", pointer(i, key), fmt)

    def ratio_share(self, policy: str, cycle: str, protocol: str) -> Cell:
        i = self.index.get((policy, cycle, protocol))
        if i is None:
            return Cell("-")
        row = self.rows[i]
        parts = [("results.json", pointer(i, "ratio_vs_front_pct"), ".1f")]
        template = "{}"
        if row.get("oracle_gain_share") is not None:
            parts.append(("results.json", pointer(i, "oracle_gain_share"), ".2f"))
            template = "{} ({})"
        if row.get("trip_completed") is False:
            template += " incomplete"
        return self.ledger.cells(template, parts)

    def paper_cell(self, cycle: str, car: str, key: str, fmt: str) -> Cell:
        if car not in self.ledger.load(self.paper)["cycles"].get(cycle, {}):
            return Cell("")
        return self.ledger.num(self.paper, pointer("cycles", cycle, car, key), fmt)

    # --- sections -----------------------------------------------------------------------

    def headline(self, with_paper: bool = True) -> str:
        """Ratio % (oracle share) per cycle, trip and paper protocol side by side (with the
        paper's figures under each policy unless ``with_paper`` is False)."""
        columns = [(p, c) for p in ("trip", "paper") for c in self.cycles]
        headers = ["policy"] + [f"{c} ({p})" for p, c in columns]
        rows: list[list[Any]] = []
        for policy in self.rows_in_order():
            rows.append([policy] + [self.ratio_share(policy, c, p) for p, c in columns])
            if policy == "front":
                continue
            paper = [
                self.paper_cell(c, policy, "ratio_pct", ".1f") if p == "paper" else ""
                for p, c in columns
            ]
            if with_paper and any(isinstance(x, Cell) and x.refs for x in paper):
                rows.append([f"*{policy}, Kim & Kim (CarMaker)*", *paper])
            seeds = self._seed_row(policy, columns)
            if seeds:
                rows.append(seeds)
        return self.ledger.table(headers, rows)

    def _seed_row(self, policy: str, columns: list[tuple[str, str]]) -> list[Any]:
        """Mean ± std over the seeds of ``ecoacc rl study`` (all-cycles models), if run."""
        cells: list[Any] = []
        label = ""
        for protocol, cycle in columns:
            study = self.rl_studies.get(protocol)
            i = self._summary_index(study, policy, cycle) if study else None
            if study is None or i is None:
                cells.append("")
                continue
            path, at = study
            cells.append(self._mean_std(path, at + pointer("summary", i, "ratio_vs_front_pct")))
            label = f"*{policy} over the seeds: mean ± std*"  # how many: the seed section
        return [label, *cells] if label else []

    def _summary_index(self, study: tuple[str, str], policy: str, cycle: str) -> int | None:
        rows = self.ledger.get(study[0], study[1] + "/summary")
        return next(
            (i for i, r in enumerate(rows) if r["algo"] == policy and r["cycle"] == cycle), None
        )

    def _rl_studies(self) -> dict[str, tuple[str, str]]:
        """Evaluation protocol -> (file, JSON pointer) of the ``ecoacc rl study`` (all-cycles
        models) of this run's models: a subfolder's ``rl_study.json``, else an entry of the
        committed seed summary; its first seed's models are the ones evaluated here."""
        evaluated = {
            Path(p).stem for paths in self.state.get("artefacts", {}).values() for p in paths
        }
        candidates = [(p.relative_to(self.folder).as_posix(), "") for p in self._study_files()]
        summary = seed_summary_path()
        if summary.is_file():
            studies = self.ledger.load(summary)["studies"]
            candidates += [(str(summary), pointer("studies", i)) for i in range(len(studies))]
        found: dict[str, tuple[str, str]] = {}
        for path, at in candidates:
            study = self.ledger.get(path, at)
            first = set(_first_seed_models(study))
            if study["protocol"] == "all-cycles" and first and first <= evaluated:
                found.setdefault(study["eval_protocol"], (path, at))
        return found

    def _study_files(self) -> list[Path]:
        return sorted(self.folder.glob(f"*/{RL_STUDY_FILE}"))

    def rows_in_order(self) -> list[str]:
        """The paper's rows: the evaluated policies and, as empty rows, the skipped ones."""
        return [p for p in ALL_POLICIES if p in self.policies or p in self.skipped]

    @property
    def skipped(self) -> dict[str, str]:
        return self.state.get("skipped", {})

    def front_trace(self) -> str:
        """How closely the front vehicle (the reference row) drove each cycle's trace."""
        rows = [
            [
                CYCLE_TITLES.get(cycle, cycle),
                self.result("front", cycle, "paper", "trace_deficit_steps", "d"),
                self.result("front", cycle, "paper", "trace_max_speed_deficit_mps", ".3f"),
                self.result("front", cycle, "paper", "trace_distance_short_m", ".3f"),
            ]
            for cycle in self.cycles
        ]
        headers = ["cycle", "steps below the trace", "largest speed deficit [m/s]"]
        headers += ["distance short of the trace [m]"]
        return (
            "Where the trace asks for more than the car's torque or speed limits give, the "
            "front vehicle drives it as closely as they allow:\n\n"
            + self.ledger.table(headers, rows)
        )

    def motor_fit(self) -> str:
        fit = "motor_fit.json"
        rows = [
            [
                "P_mot(v, F_m)",
                self.ledger.num(fit, "/power_rrmse", ".4f"),
                self.ledger.num(self.paper, "/fits/power_rrmse", ".4f"),
            ],
            [
                "F_m,max / F_m,min",
                self.ledger.num(fit, "/limit_rrmse", ".4f"),
                self.ledger.num(self.paper, "/fits/limit_rrmse", ".4f"),
            ],
        ]
        table = self.ledger.table(["fit", "RRMSE (ours)", "RRMSE (paper)"], rows)
        coeffs = self.ledger.table(
            ["c1", "c2", "c3", "c4", "c5", "c6", "F_bar [N]", "c0 [N]", "c1 [W]"],
            [
                [self.ledger.num(fit, pointer("power_coeffs", k), ".6g") for k in range(6)]
                + [
                    self.ledger.num(fit, "/force_bar_N", ".1f"),
                    self.ledger.num(fit, "/limit_c0_N", ".2f"),
                    self.ledger.num(fit, "/limit_c1_W", ".0f"),
                ]
            ],
        )
        figures.motor_fit_figure(self.folder / "config.toml", self.folder / "motor_fit.png")
        return "\n\n".join(
            [
                "`P_mot = c1 v + c2 v^3 + c3 v^5 + c4 v F_m + c5 v F_m^2 + c6 v^3 F_m`, "
                "`F_m,max(v) = min(F_bar, c0 + c1/v)`, least squares on the ADVISOR map.",
                table,
                coeffs,
                "![motor fit](motor_fit.png)",
            ]
        )

    def comparison(self, cycle: str) -> str:
        """The paper's Table "Comparisons of energy efficiency" for one cycle, both protocols."""
        headers = ["car"]
        for protocol in PROTOCOLS:
            headers += [
                f"{protocol}: distance [m]",
                f"{protocol}: km/kWh",
                f"{protocol}: ratio [%]",
                f"{protocol}: oracle share",
                f"{protocol}: collisions",
            ]
        headers += ["Kim & Kim: distance [m]", "Kim & Kim: km/kWh", "Kim & Kim: ratio [%]"]
        rows = []
        for policy in self.rows_in_order():
            row: list[Any] = [REGISTRY[policy].title if policy in REGISTRY else policy]
            for protocol in PROTOCOLS:
                row += [
                    self.result(policy, cycle, protocol, "distance_m", ".1f"),
                    self.result(policy, cycle, protocol, "km_per_kWh", ".4f"),
                    self.result(policy, cycle, protocol, "ratio_vs_front_pct", ".1f"),
                    self.result(policy, cycle, protocol, "oracle_gain_share", ".2f"),
                    self.result(policy, cycle, protocol, "collisions", "d")
                    if policy != "front"
                    else Cell("-"),
                ]
            row += [
                self.paper_cell(cycle, policy, "distance_m", ".2f"),
                self.paper_cell(cycle, policy, "km_per_kWh", ".4f"),
                self.paper_cell(cycle, policy, "ratio_pct", ".1f"),
            ]
            rows.append(row)
        return self.ledger.table(headers, rows)

    def cycle_figures(self) -> str:
        runs = figures.load_runs(self.folder / "trajectories.npz")
        parts = []
        for cycle in self.cycles:
            name = f"cycle_{cycle}.png"
            figures.cycle_figure(runs, cycle, self.folder / name)
            parts.append(f"![{cycle}: speed, travel distance and gap]({name})")
        self.files_used.append(self.folder / "trajectories.npz")
        return "\n\n".join(parts)

    def value_table(self) -> str:
        npz = Path(self.state["value_table"]["npz"])
        meta = npz.with_suffix(".json")
        figures.value_table_figure(npz, self.folder / "value_table.png")
        self.files_used.append(npz)
        axes = [("gap_m", "gap [m]"), ("speed_mps", "host speed [m/s]")]
        axes.append(("front_speed_mps", "front speed [m/s]"))
        rows = [
            [
                label,
                self.ledger.num(meta, pointer("axes", key, "n"), "d"),
                self.ledger.num(meta, pointer("axes", key, "step"), "g"),
            ]
            for key, label in axes
        ]
        grid = self.ledger.table(["axis", "points", "step"], rows)
        solve = self.ledger.table(
            ["discount", "iterations", "residual [J]", "solve time [s]", "evaluations per s"],
            [
                [
                    self.ledger.num(meta, "/discount", "g"),
                    self.ledger.num(meta, "/convergence/iterations", "d"),
                    self.ledger.num(meta, "/convergence/residual_J", ".1f"),
                    self.ledger.num(meta, "/convergence/seconds", ".0f"),
                    self.ledger.num(meta, "/convergence/evaluations_per_second", ".3g"),
                ]
            ],
        )
        return "\n\n".join([grid, solve, "![value table slices](value_table.png)"])

    def adp(self) -> str:
        paths = self.state.get("artefacts", {}).get("adp")
        if not paths:
            return f"Not evaluated: {self.skipped.get('adp', 'no model')}."
        path = paths[0]
        metrics = self.ledger.load(path)
        figures.loss_figure(metrics, self.folder / "adp_loss.png")
        table = self.ledger.table(
            [
                "held-out RRMSE",
                "paper RRMSE",
                "held-out RMSE [J]",
                "feasibility accuracy",
                "epochs",
                "ONNX vs torch, max rel. error",
            ],
            [
                [
                    self.ledger.num(path, "/training/holdout_rrmse", ".4f"),
                    self.ledger.num(self.paper, "/fits/adp_value_rrmse", ".4f"),
                    self.ledger.num(path, "/training/holdout_rmse_J", ".3g"),
                    self.ledger.num(path, "/training/holdout_feasibility_accuracy", ".4f"),
                    self.ledger.num(path, "/training/epochs", "d"),
                    self.ledger.num(path, "/onnx_validation/max_rel_error_value", ".2g"),
                ]
            ],
        )
        return f"Model `{Path(path).stem}`.\n\n{table}\n\n![ADP loss curve](adp_loss.png)"

    def rl(self) -> str:
        parts = []
        for algo in names_of(PolicyKind.POLICY_NETWORK):
            paths = self.state.get("artefacts", {}).get(algo)
            if not paths:
                parts.append(f"**{algo.upper()}**: not evaluated: {self.skipped.get(algo)}.")
                continue
            rows, images = [], []
            for path in paths:
                metrics = self.ledger.load(path)
                trained_on = "+".join(metrics["metadata"]["train_cycles"])
                name = f"rewards_{Path(path).stem}.png"
                title = f"{algo.upper()} on {trained_on}"
                figures.reward_figure(metrics, title, self.folder / name)
                images.append(f"![{title}: episodic rewards]({name})")
                rows.append([trained_on, *self._training_cells(path, metrics)])
            headers = ["trained on", "teacher", "teacher's transitions", "episodes"]
            headers += ["env steps", "env steps/s", "seconds", "best episode (kept)", "stopped by"]
            parts += [f"**{algo.upper()}**", self.ledger.table(headers, rows), *images]
        return "\n\n".join(parts)

    def rl_seeds(self) -> str:
        """Per evaluation protocol: the statistics over the seeds and the spread figure."""
        if not self.rl_studies:
            return (
                "No `ecoacc rl study` of this run's models in this folder or the seed summary "
                "(for example "
                f"`ecoacc rl study --algo dqn,ddpg --seeds 5 --out {self.folder}/rl_study_trip`)."
            )
        parts = []
        for protocol, (path, at) in sorted(self.rl_studies.items()):
            study = self.ledger.get(path, at)
            rows = []
            for i, row in enumerate(study["summary"]):
                ratio = at + pointer("summary", i, "ratio_vs_front_pct")
                share = at + pointer("summary", i, "oracle_gain_share")
                rows.append(
                    [
                        row["algo"],
                        row["cycle"],
                        self.ledger.num(path, at + pointer("summary", i, "seeds"), "d"),
                        self._mean_std(path, ratio),
                        self.ledger.cells(
                            "{} - {}",
                            [(path, f"{ratio}/min", ".1f"), (path, f"{ratio}/max", ".1f")],
                        ),
                        self._mean_std(path, share, ".3f"),
                        self.ledger.cells(
                            "{} of {}",
                            [
                                (path, at + pointer("summary", i, "rl_beat_dagger"), "d"),
                                (path, at + pointer("summary", i, "with_teacher"), "d"),
                            ],
                        ),
                        self._objective_count(path, at + pointer("summary", i), row),
                        self.ledger.num(path, at + pointer("summary", i, "collisions"), "d"),
                    ]
                )
            headers = ["algorithm", "cycle", "seeds", "ratio [%] mean ± std", "ratio min - max"]
            headers += ["oracle share mean ± std", "RL phase > its DAgger start, validation"]
            headers += ["on the training objective", "collisions"]
            versions = "; ".join(
                f"{v} (seeds {', '.join(map(str, seeds))})"
                for v, seeds in study.get("toolkit_versions", {}).items()
            )
            where = f"`{path}`" if not at else f"`{SEED_SUMMARY}`, the committed seed summary"
            parts += [
                f"**{protocol} protocol** ({where}; models trained on all cycles, one per seed, "
                f"by toolkit {versions}):",
                self.ledger.table(headers, rows),
            ]
            study_figure = self.folder / Path(path).parent / RL_STUDY_FIGURE
            if not at and study_figure.is_file():
                figure = f"rl_seeds_{protocol}.png"
                shutil.copyfile(study_figure, self.folder / figure)
                parts.append(f"![RL over seeds, {protocol} protocol]({figure})")
        return "\n\n".join(parts)

    def _objective_count(self, path: str, at: str, row: dict[str, Any]) -> Any:
        """``k of n`` seeds above their clone on the training objective; "-" where a summary
        predates the measurement."""
        if not row.get("with_objective"):
            return "-"
        return self.ledger.cells(
            "{} of {}",
            [
                (path, f"{at}/rl_beat_dagger_objective", "d"),
                (path, f"{at}/with_objective", "d"),
            ],
        )

    def _mean_std(self, path: str, stat: str, fmt: str = ".1f") -> Cell:
        return self.ledger.cells(
            "{} ± {}", [(path, f"{stat}/mean", fmt), (path, f"{stat}/std", fmt)]
        )

    def _training_cells(self, path: str, metrics: dict[str, Any]) -> list[Any]:
        """Teacher (episode 0 of "best episode" is its DAgger clone), training cost, outcome."""
        pre = metrics.get("pretraining")
        teacher: list[Any] = ["none", "-"]
        if pre:
            teacher = [
                pre["teacher"],
                self.ledger.num(path, pointer("pretraining", "transitions"), "d"),
            ]
        keys = [("episodes", "d"), ("env_steps", "d"), ("env_steps_per_second", ".0f")]
        keys += [("seconds", ".0f"), ("best_evaluated_episode", "d")]
        cells: list[Any] = [self.ledger.num(path, pointer("training", k), f) for k, f in keys]
        return [*teacher, *cells, str(metrics["training"].get("stopped_by", ""))]

    def gap_window(self) -> str | None:
        """The ``ecoacc study gap-window`` in a subfolder (the first, by name), if run:
        ratio % (oracle share) per largest gap, policy and cycle, and its figure."""
        found = sorted(self.folder.glob(f"*/{GAP_WINDOW_FILE}"))
        if not found:
            return None
        path = found[0].relative_to(self.folder).as_posix()
        study = self.ledger.load(path)
        cycles = list(study["cycles"])
        rows: list[list[Any]] = []
        for i, window in enumerate(study["windows"]):
            policies = dict.fromkeys(r["policy"] for r in window["rows"] if r["policy"] != "front")
            for policy in policies:
                cells = [self._gap_window_cell(path, i, window, policy, c) for c in cycles]
                gap = self.ledger.num(path, pointer("windows", i, "gap_max_m"), ".0f")
                rows.append([gap, policy, *cells])
        headers = ["largest gap [m]", "policy", *cycles]
        figure = f"gap_window_{study['protocol']}.png"
        shutil.copyfile(found[0].parent / GAP_WINDOW_FIGURE, self.folder / figure)
        left_out = ", ".join(study.get("left_out", []))
        not_in = f" Not in the study: {left_out} (each window needs its own trained model)."
        return "\n\n".join(
            [
                f"`{path}` ({study['protocol']} protocol, config {study['config_source']}): "
                "the DP table and the oracle of each largest gap (`[constraints] gap_max_m`), "
                "their grids scaled to it; ratio to the front vehicle [%] (oracle share)."
                + (not_in if left_out else ""),
                self.ledger.table(headers, rows),
                f"![ratio against the largest gap, {study['protocol']} protocol]({figure})",
            ]
        )

    def scenarios(self) -> str | None:
        """The scenario suite of the main job (``scenarios/scenarios.json``), if run: the
        smallest TTC of every run, or its collision's closing speed, scenario by controller."""
        path = f"{SCENARIOS_DIR}/scenarios.json"
        if not (self.folder / path).is_file():
            return None
        runs = self.ledger.load(path)["runs"]
        columns = list(dict.fromkeys(run_label(r["policy"], r["runner"]) for r in runs))
        by_scenario: dict[str, dict[str, Cell | str]] = {}
        verdicts: dict[str, str] = {}
        for i, run in enumerate(runs):
            by_scenario.setdefault(run["scenario"], {})[run_label(run["policy"], run["runner"])] = (
                self._scenario_cell(path, i, run)
            )
            verdicts[run["scenario"]] = verdict_text(run["avoidable"])
        rows = [
            [name, verdicts[name], *(cells.get(c, "") for c in columns)]
            for name, cells in sorted(by_scenario.items())
        ]
        bad = [r for r in runs if r["collision"] and r["avoidable"] is True]
        verdict = (
            "No collision in any scenario the physics allows avoiding."
            if not bad
            else "Avoidable, yet collided: "
            + ", ".join(f"{run_label(r['policy'], r['runner'])} in {r['scenario']}" for r in bad)
            + "."
        )
        return "\n\n".join(
            [
                f"`{path}`: the shipped suite (docs/scenarios.md) for every evaluated policy "
                'and, as "(C)", its exported step function. Each cell is the smallest TTC [s] '
                '("-": never closing in) or **hit** and the closing speed [m/s] of a collision; '
                '"avoidable" is decided from the physics and the configuration before the run.',
                self.ledger.table(["scenario", "avoidable", *columns], rows),
                verdict,
            ]
        )

    def _scenario_cell(self, path: str, i: int, run: dict[str, Any]) -> Cell | str:
        if run["collision"]:
            return self.ledger.cells(
                "**hit {}**", [(path, pointer("runs", i, "impact_speed_mps"), ".1f")]
            )
        if run["min_ttc_s"] is None:
            return "-"
        return self.ledger.num(path, pointer("runs", i, "min_ttc_s"), ".1f")

    def _gap_window_cell(
        self, path: str, i: int, window: dict[str, Any], policy: str, cycle: str
    ) -> Cell:
        """Ratio (oracle share) of one run of window ``i``; a trip not completed says so."""
        j = next(
            k for k, r in enumerate(window["rows"]) if (r["policy"], r["cycle"]) == (policy, cycle)
        )
        row = window["rows"][j]
        if row.get("trip_completed") is False:
            return Cell("trip not completed")
        parts = [(path, pointer("windows", i, "rows", j, "ratio_vs_front_pct"), ".1f")]
        template = "{}"
        if policy != "oracle" and row.get("oracle_gain_share") is not None:
            parts.append((path, pointer("windows", i, "rows", j, "oracle_gain_share"), ".2f"))
            template = "{} ({})"
        return self.ledger.cells(template, parts)

    def footprint(self) -> str:
        if not (self.folder / "footprint.json").is_file():
            return "Not measured in this run (`ecoacc pipeline --no-footprint`)."
        data = self.ledger.load("footprint.json")
        f = "footprint.json"
        rows = [
            [
                f"`{entry['entry']}`",
                self.ledger.num(f, pointer(name, "rom_bytes"), ",d"),
                self.ledger.num(f, pointer(name, "ppc750", "rom_bytes"), ",d")
                if "ppc750" in entry
                else Cell("-"),
                self.ledger.cells(
                    "{} + {}",
                    [(f, pointer(name, "ram_bytes"), "d"), (f, pointer(name, "state_bytes"), "d")],
                ),
                self.ledger.num(f, pointer(name, "stack_bytes"), ",d"),
                self.ledger.num(f, pointer(name, "ppc750", "stack_bytes"), ",d")
                if "ppc750" in entry
                else Cell("-"),
                self.ledger.cells(
                    "{} / {}",
                    [
                        (f, pointer(name, "instructions_max"), ",d"),
                        (f, pointer(name, "instructions_mean"), ",.0f"),
                    ],
                )
                if entry["calls_measured"]
                else Cell("-"),
                self.ledger.num(f, pointer(name, "ppc750_estimate_us"), ".2f", 1e-3)
                if entry["calls_measured"]
                else Cell("-"),
            ]
            for name, entry in sorted(data.items(), key=lambda item: _entry_order(item[0]))
        ]
        headers = ["entry", "ROM x86-64 [B]", "ROM PPC750 [B]", "RAM static + state [B]"]
        headers += ["worst stack x86-64 [B]", "worst stack PPC750 [B]"]
        headers += ["instructions per call, max / mean", "PPC750 @ 900 MHz [ms] (estimate)"]
        return (
            self.ledger.table(headers, rows)
            + "\n\ngcc `-O2`, x86-64, and `powerpc-linux-gnu-gcc -mcpu=750 -O2` (ROM and stack "
            "measured on its objects); instructions from callgrind over the golden input vectors "
            "on x86-64; the PPC750 time is the x86 count at one instruction per cycle, a lower "
            "bound: the PowerPC build itself, counted under qemu-ppc, needs 1.7 (DP) to 6.3 "
            "(DDPG) times the x86-64 instructions, which run the networks on SSE vectors "
            "(`benchmarks/ppc_step.py`, docs/experiments.md)."
        )

    def fmu(self) -> str:
        """The FMUs of the export: size and the closed-loop check through FMPy."""
        path = self.folder / "fmu" / "fmu_checks.json"
        if not path.is_file():
            return "Not built in this run."
        f = "fmu/fmu_checks.json"
        rows = []
        for i, entry in enumerate(self.ledger.load(f)):
            for j, run in enumerate(entry["runs"]):
                rows.append(
                    [
                        f"`{entry['fmu']}`",
                        self.ledger.num(f, pointer(i, "bytes"), ",d"),
                        run["cycle"],
                        self.ledger.cells(
                            "{}/{}",
                            [
                                (f, pointer(i, "runs", j, "identical_steps"), "d"),
                                (f, pointer(i, "runs", j, "steps"), "d"),
                            ],
                        ),
                        self.ledger.num(f, pointer(i, "runs", j, "km_per_kWh_difference"), "g"),
                    ]
                )
        headers = ["FMU", "bytes", "cycle", "identical commands (FMU / C)", "km/kWh FMU - C"]
        return (
            self.ledger.table(headers, rows)
            + "\n\nEach FMU (FMI 3.0, and FMI 2.0 with the suffix `_fmi2`) drives the plant "
            "through FMPy, beside the exported C in the software loop (ctypes), paper protocol."
        )

    def hil(self) -> str:
        info = self.state.get("stages", {}).get("hil", {})
        if "skipped" in info or not info:
            return f"Not run: {info.get('skipped', 'no HiL stage in this run')}."
        rows = []
        for name in sorted(info["runs"], key=_hil_order):
            f = f"hil/{name}"
            run = self.ledger.load(f)
            rows.append(
                [
                    run["policy"],
                    run["cycle"],
                    run["transport"],
                    self.ledger.num(f, "/km_per_kWh", ".4f"),
                    self.ledger.num(f, "/ratio_vs_front_pct", ".1f"),
                    self.ledger.num(f, "/collisions", "d"),
                    self.ledger.num(f, "/steps_per_second", ".0f"),
                    self.ledger.cells(
                        "{} / {} / {}",
                        [
                            (f, "/latency_median_ms", ".2f"),
                            (f, "/latency_p99_ms", ".2f"),
                            (f, "/latency_max_ms", ".2f"),
                        ],
                    ),
                    self.ledger.cells(
                        "{}/{}",
                        [
                            (f, "/sil_agreement/identical_steps", "d"),
                            (f, "/sil_agreement/steps_compared", "d"),
                        ],
                    ),
                    self.ledger.num(f, "/sil_agreement/km_per_kWh_difference_pct", "+.4f"),
                ]
            )
        headers = ["policy", "cycle", "transport", "km/kWh", "ratio [%]", "collisions"]
        headers += ["steps/s", "latency median / p99 / max [ms]", "SIL: identical commands"]
        headers += ["km/kWh HiL - SIL [%]"]
        return (
            self.ledger.table(headers, rows)
            + "\n\nLock-step mode, paper protocol; the plant integrates at `[hil] plant_substeps` "
            "per control period; the latency includes the controller's step."
        )

    def sources(self) -> str:
        files = sorted({Path(p).resolve() for p in self._cited_files() + self.files_used})
        lines = [f"- `{self.ledger.relative(p)}` sha256 `{file_sha256(p)[:16]}`" for p in files]
        return "\n".join(lines)

    def _cited_files(self) -> list[Path]:
        files = []
        for table in self.ledger.tables:
            for row in table["rows"]:
                files += [self.folder / ref["file"] for cell in row for ref in cell["refs"]]
        return files

    def oracle_pricing(self) -> str:
        """How the run's oracle priced its moves (``[oracle] energy`` of its config.toml)."""
        path = self.folder / "config.toml"
        config = Config()
        if path.is_file():
            self.files_used.append(path)
            config = load_config(path)
        return ORACLE_PRICING[config.oracle.energy]

    # --- the document -------------------------------------------------------------------

    def markdown(self) -> str:
        version, source = self.state["toolkit_version"], self.state["config_source"]
        parts = [
            "# Eco-ACC results: the paper's comparison, reproduced",
            f"ecoacc-codegen {version}, config: {source}. Every number in a table below is "
            "read from a result file of this folder (`report_sources.json` says which file "
            "and key); energy is the plant's (ADVISOR motor map).",
            "Protocols: **paper**, the run ends with the cycle wherever the host is; **trip**, "
            "the run goes on until the host has stopped within 50 m behind the parked front car. "
            "Ratio: km/kWh in % of the front vehicle's; oracle share: the share of the oracle's "
            f"saving in kWh/km a controller achieves. {self.oracle_pricing()}",
            "## Headline: ratio to the front vehicle [%] (oracle share)",
            self.headline(),
            f"![US06: speed, travel distance and gap]({HEADLINE_FIGURE})",
        ]
        if self.skipped:
            parts.append(
                "Not evaluated: "
                + "; ".join(f"{p}: {why}" for p, why in self.skipped.items())
                + "."
            )
        if "front" in self.policies:
            parts += ["## The front vehicle on its trace", self.front_trace()]
        parts += ["## Motor model fit", self.motor_fit()]
        for cycle in self.cycles:
            parts += [
                f"## Energy efficiency: {CYCLE_TITLES.get(cycle, cycle)}",
                self.comparison(cycle),
            ]
        parts += ["## Speed, travel distance and gap per cycle", self.cycle_figures()]
        parts += ["## DP-Backward value table", self.value_table()]
        parts += ["## ADP value network", self.adp()]
        parts += ["## Reinforcement learning: episodic rewards", self.rl()]
        parts += ["## Reinforcement learning over seeds", self.rl_seeds()]
        gap_window = self.gap_window()
        if gap_window is not None:
            parts += ["## Gap window: what a longer sensor range is worth", gap_window]
        scenarios = self.scenarios()
        if scenarios is not None:
            parts += ["## Scenarios: cut-ins, stops, dropouts, noise and delays", scenarios]
        parts += ["## Footprint of the exported C", self.footprint()]
        parts += ["## FMUs (co-simulation, FMI 3.0 and 2.0)", self.fmu()]
        parts += ["## HiL over virtual SocketCAN", self.hil()]
        parts += ["## Result files", self.sources()]
        return "\n\n".join(parts) + "\n"


def seed_summary_path() -> Path:
    """The committed seed summary (package data)."""
    return data_dir() / SEED_SUMMARY


def _first_seed_models(study: dict[str, Any]) -> list[str]:
    """The model stems of a study's first seed: listed in a seed summary, else from its runs."""
    if "first_seed_models" in study:
        return list(study["first_seed_models"])
    first = study["seeds"][0]
    return [r["model"] for r in study.get("runs", []) if r["seed"] == first and r.get("model")]


def _entry_order(name: str) -> tuple[int, str]:
    """Policies in the paper's order, then the networks."""
    return (ALL_POLICIES.index(name), name) if name in ALL_POLICIES else (len(ALL_POLICIES), name)


def _hil_order(run_file: str) -> tuple[tuple[int, str], int]:
    policy, cycle = Path(run_file).stem.split("-")[1:3]
    order = list(CYCLE_TITLES)
    return _entry_order(policy), order.index(cycle) if cycle in order else len(order)


def write_report(folder: str | Path) -> Path:
    """Write ``report.md``, its PNGs and ``report_sources.json`` into ``folder``."""
    folder = Path(folder)
    report = Report(folder)
    text = report.markdown()
    write_json_atomic(folder / "report_sources.json", report.ledger.sources())
    return write_text_atomic(folder / "report.md", text)
