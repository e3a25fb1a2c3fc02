"""The main job and its report: a tiny configuration end to end, every table number traced."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import shutil
import tomllib
from pathlib import Path
from typing import Any

import pytest
from coarse_config import TINY_ADP, TINY_DAGGER

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import config_to_toml, load_config
from ecoacc_codegen.errors import EcoAccError
from ecoacc_codegen.export.components import step_policies
from ecoacc_codegen.hil.batch import hil_unavailable
from ecoacc_codegen.report.ledger import Ledger, check_sources, pointer, resolve_pointer

#: TINY_ADP plus a few-episode RL run: everything trains in seconds and learns nothing.
TINY_TOML = """
[dp]
gap_step_m = 40.0
speed_step_mps = 2.0
discount = 0.99
evaluation_sweeps = 15
tolerance_J = 50.0
[oracle]
gap_step_m = 10.0
speed_step_mps = 1.0
[adp]
epochs = 30
hidden_units = 24
batch_size = 1024
feasible_value_cap = 0.4
table_speed_refinement = 1
seeds = 1
[rl]
episodes = 3
learning_starts = 50
buffer_size = 2000
actor_units = 16
critic_units = 16
eval_every_episodes = 3
exploring_starts = 1.0
dagger_rounds = 1
dagger_exploring_starts = 0
bc_epochs = 2
critic_warmup_steps = 50
"""

TABLE_LINE = re.compile(r"^\|.*\|$")


def test_tiny_toml_is_the_shared_tiny_adp_config() -> None:
    parsed = tomllib.loads(TINY_TOML)
    for section in ("dp", "oracle", "adp"):
        assert parsed[section] == TINY_ADP[section]
    assert {k: parsed["rl"][k] for k in TINY_DAGGER} == TINY_DAGGER


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path | str]:
    """``ecoacc pipeline --train`` on the tiny config and one cycle, run twice."""
    root = tmp_path_factory.mktemp("pipeline")
    config = root / "tiny.toml"
    config.write_text(TINY_TOML, encoding="utf-8")
    out = root / "results"
    argv = ["pipeline", "--config", str(config), "--cycle", "us06", "--out", str(out)]
    argv += ["--artifacts", str(root / "artifacts"), "--generated", str(root / "generated")]
    argv += ["--train"]
    logs = []
    for _ in range(2):
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            status = main(argv)
        assert status == 0, buffer.getvalue()[-3000:]
        logs.append(buffer.getvalue())
    return {"out": out, "root": root, "first": logs[0], "second": logs[1]}


def markdown_tables(text: str) -> list[list[list[str]]]:
    """The tables of a Markdown document: rows of cell texts, header and rule left out."""
    tables, current = [], []
    for line in [*text.splitlines(), ""]:
        if TABLE_LINE.match(line):
            current.append([c.strip() for c in line.strip()[1:-1].split(" | ")])
        elif current:
            tables.append([row for row in current[2:]])
            current = []
    return tables


@pytest.mark.slow
def test_the_report_has_every_row_of_the_papers_table(tiny_run) -> None:
    out = tiny_run["out"]
    report = (out / "report.md").read_text(encoding="utf-8")
    for section in (
        "## Headline",
        "## Motor model fit",
        "## Energy efficiency: US06",
        "## DP-Backward value table",
        "## ADP value network",
        "## Reinforcement learning",
        "## Footprint of the exported C",
        "## HiL over virtual SocketCAN",
    ):
        assert section in report, section
    comparison = report.split("## Energy efficiency: US06")[1].split("##")[0]
    for car in ("front vehicle", "IDM", "DP-I", "DP-II", "ADP", "DQN", "DDPG", "oracle"):
        assert f"| {car}" in comparison, car
    for png in re.findall(r"\]\(([^)]+\.png)\)", report):
        assert (out / png).read_bytes().startswith(b"\x89PNG"), png
    rows = json.loads((out / "results.json").read_text(encoding="utf-8"))
    assert {r["policy"] for r in rows} == {
        "front",
        "idm",
        "dp1",
        "dp2",
        "adp",
        "dqn",
        "ddpg",
        "oracle",
    }


@pytest.mark.slow
def test_every_number_in_the_report_tables_is_traceable(tiny_run) -> None:
    out = tiny_run["out"]
    sources = json.loads((out / "report_sources.json").read_text(encoding="utf-8"))
    assert check_sources(out, sources) == []
    md_tables = markdown_tables((out / "report.md").read_text(encoding="utf-8"))
    ledger_tables = [[[c["text"] for c in row] for row in t["rows"]] for t in sources["tables"]]
    assert md_tables == ledger_tables  # every table of report.md is one the ledger cited
    cited = sum(bool(c["refs"]) for t in sources["tables"] for row in t["rows"] for c in row)
    assert cited > 150
    cells = [c for t in sources["tables"] for row in t["rows"] for c in row]
    files = {r["file"] for c in cells for r in c["refs"]}
    assert "results.json" in files and "motor_fit.json" in files
    assert any(f.endswith("paper_results.json") for f in files)


@pytest.mark.slow
def test_a_changed_result_file_is_caught(tiny_run, tmp_path: Path) -> None:
    copy = tmp_path / "results"
    shutil.copytree(tiny_run["out"], copy)
    sources = json.loads((copy / "report_sources.json").read_text(encoding="utf-8"))
    # the relative paths to files outside the folder no longer resolve from the copy
    for table in sources["tables"]:
        for row in table["rows"]:
            for cell in row:
                for ref in cell["refs"]:
                    if ref["file"].startswith(".."):
                        ref["file"] = str((tiny_run["out"] / ref["file"]).resolve())
    assert check_sources(copy, sources) == []
    rows = json.loads((copy / "results.json").read_text(encoding="utf-8"))
    rows[0]["km_per_kWh"] += 0.5
    (copy / "results.json").write_text(json.dumps(rows), encoding="utf-8")
    problems = check_sources(copy, sources)
    assert problems and all("table" in p for p in problems)


@pytest.mark.slow
def test_a_second_run_reuses_every_stage(tiny_run) -> None:
    second = tiny_run["second"]
    reused = second.count("unchanged since the last run")
    assert reused >= 2 + (hil_unavailable("vcan0") is None), second
    state = json.loads((tiny_run["out"] / "pipeline.json").read_text(encoding="utf-8"))
    assert {"evaluate", "export", "hil"} <= set(state["stages"])


@pytest.mark.slow
def test_hil_section_comes_from_the_runs_or_says_why_not(tiny_run) -> None:
    out = tiny_run["out"]
    report = (out / "report.md").read_text(encoding="utf-8")
    hil = report.split("## HiL over virtual SocketCAN")[1].split("##")[0]
    why = hil_unavailable("vcan0")
    if why is None:
        runs = sorted((out / "hil").glob("hil-*.json"))
        assert len(runs) == 5  # dp1, dp2, adp, dqn, ddpg on us06
        assert hil.count("socketcan:vcan0") == len(runs)
    else:
        assert why in hil


def test_report_without_a_pipeline_run_says_so(capsys, tmp_path: Path) -> None:
    assert main(["report", "--out", str(tmp_path)]) == 2
    assert "run 'ecoacc pipeline" in capsys.readouterr().err


def test_an_uncited_number_is_refused(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path)
    (tmp_path / "r.json").write_text('{"a": [1.25, null]}', encoding="utf-8")
    cell = ledger.num("r.json", "/a/0", ".1f")
    assert cell.text == "1.2" and ledger.num("r.json", "/a/1", ".1f").text == "-"
    assert "| 1.2 |" in ledger.table(["x", "y"], [["dp1", cell]])
    with pytest.raises(EcoAccError, match="uncited number"):
        ledger.table(["x"], [["about 3.5 kWh"]])


def test_json_pointers_escape_slashes() -> None:
    doc = {"a/b": {"c~d": [10, 20]}}
    assert resolve_pointer(doc, pointer("a/b", "c~d", 1)) == 20
    with pytest.raises(EcoAccError):
        resolve_pointer(doc, "/missing")


def test_pipeline_rejects_a_bad_cycle_before_any_work(capsys, tmp_path: Path) -> None:
    assert main(["pipeline", "--cycle", "nope", "--out", str(tmp_path / "r")]) == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_report_fills_the_readme_block(tiny_run, capsys, tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\nbefore\n<!-- results:start -->\nold\n<!-- results:end -->\nafter\n")
    out = str(tiny_run["out"])
    assert main(["report", "--out", out, "--readme", str(readme)]) == 0
    text = readme.read_text(encoding="utf-8")
    assert "old" not in text and text.startswith("# x\n\nbefore\n") and text.endswith("after\n")
    assert "| policy | us06 (trip) | us06 (paper) |" in text
    assert "| dp1 |" in text and "*dp1, Kim & Kim (CarMaker)*" in text
    assert (tmp_path / "docs" / "results_cycle_us06.png").read_bytes().startswith(b"\x89PNG")
    readme.write_text("no markers\n")
    assert main(["report", "--out", out, "--readme", str(readme)]) == 2
    assert "results:start" in capsys.readouterr().err


@pytest.mark.slow
def test_the_main_job_completes_for_a_car_without_shipped_models(tmp_path: Path) -> None:
    """A 2000 kg car: nothing learned matches it, so ADP, DQN and DDPG are left out (one
    line each in the log and the report); DP-I and DP-II are exported, built and run."""
    car = tmp_path / "car.toml"
    dp_and_oracle = TINY_TOML.split("[adp]")[0]
    car.write_text(dp_and_oracle + "[vehicle]\nmass_kg = 2000.0\n", encoding="utf-8")
    out, generated = tmp_path / "results", tmp_path / "generated"
    argv = ["pipeline", "--config", str(car), "--cycle", "us06", "--out", str(out)]
    argv += ["--artifacts", str(tmp_path / "artifacts"), "--generated", str(generated)]
    argv += ["--no-footprint"]
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = main(argv)
    log = buffer.getvalue()
    assert status == 0, log[-3000:]
    for learned in ("adp", "dqn", "ddpg"):
        assert sum(line.strip().startswith(f"{learned}: skipped") for line in log.splitlines()) == 1
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "Not evaluated: adp:" in report and "dqn:" in report and "ddpg:" in report
    manifest = json.loads((generated / "manifest.json").read_text(encoding="utf-8"))
    assert set(step_policies(manifest)) == {"dp1", "dp2"}
    assert (out / "c-build" / "ecu").is_file()
    if hil_unavailable("vcan0") is None:
        assert len(sorted((out / "hil").glob("hil-*.json"))) == 2


def _seed_study(state: dict, protocol: str, foreign: bool = False) -> dict:
    """An ``ecoacc rl study`` result of two seeds on US06 (the first seed's models the run's)."""
    from ecoacc_codegen.studies.rl_seeds import summarise

    stems = {algo: Path(paths[0]).stem for algo, paths in state["artefacts"].items()}
    runs = []
    for seed, ratio in ((0, 110.0), (1, 114.0)):
        for algo in ("dqn", "ddpg"):
            model = stems[algo] if seed == 0 and not foreign else f"{algo}-us06-0000000{seed}"
            runs.append(
                {
                    "algo": algo,
                    "seed": seed,
                    "cycle": "us06",
                    "train_cycles": ["us06"],
                    "model": model,
                    "ratio_vs_front_pct": ratio,
                    "oracle_gain_share": ratio / 200.0,
                    "collisions": 0,
                    "rl_beat_dagger": seed == 1,
                    "rl_beat_dagger_objective": seed == 1,
                }
            )
    return {
        "protocol": "all-cycles",
        "eval_protocol": protocol,
        "algos": ["dqn", "ddpg"],
        "seeds": [0, 1],
        "episodes": 3,
        "runs": runs,
        "summary": summarise(runs),
        "toolkit_versions": {"0.1.0": [0], "0.2.0": [1]},
    }


@pytest.mark.slow
def test_the_seed_study_of_the_runs_models_joins_the_headline(tiny_run, tmp_path: Path) -> None:
    from ecoacc_codegen.studies.rl_seeds import write_rl_study

    copy = tmp_path / "results"
    shutil.copytree(tiny_run["out"], copy)
    state = json.loads((copy / "pipeline.json").read_text(encoding="utf-8"))
    write_rl_study(_seed_study(state, "trip"), copy / "rl_study_trip")
    write_rl_study(_seed_study(state, "paper", foreign=True), copy / "rl_study_other")
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results:start -->\n<!-- results:end -->\n", encoding="utf-8")
    assert main(["report", "--out", str(copy), "--readme", str(readme)]) == 0
    text = readme.read_text(encoding="utf-8")
    assert (
        "| *dqn over the seeds: mean ± std* | 112.0 ± 2.8 |  |" in text
    )  # trip: found; paper: not
    assert "| :--- | ---: | ---: |" in text  # the row labels stay a text column
    report = (copy / "report.md").read_text(encoding="utf-8")
    section = report.split("## Reinforcement learning over seeds")[1].split("\n## ")[0]
    assert "rl_study_trip/rl_study.json" in section and "rl_study_other" not in section
    assert "by toolkit 0.1.0 (seeds 0); 0.2.0 (seeds 1)" in section
    assert (
        "| ddpg | us06 | 2 | 112.0 ± 2.8 | 110.0 - 114.0 | 0.560 ± 0.014 | 1 of 2 | 1 of 2 | 0 |"
        in section
    )
    assert (copy / "rl_seeds_trip.png").read_bytes().startswith(b"\x89PNG")
    sources = json.loads((copy / "report_sources.json").read_text(encoding="utf-8"))
    assert check_sources(copy, sources) == []
    shutil.rmtree(copy / "rl_study_trip")
    assert main(["report", "--out", str(copy)]) == 0
    report = (copy / "report.md").read_text(encoding="utf-8")
    assert "No `ecoacc rl study` of this run's models" in report


def _window(gap_m: float, ratios: dict[str, float | None]) -> Any:
    """A gap-window study's window on US06: one row per policy (``None``: trip not completed)."""
    from ecoacc_codegen.studies.gap_window import WindowResult

    rows = [
        {
            "policy": policy,
            "cycle": "us06",
            "protocol": "trip",
            "ratio_vs_front_pct": ratio,
            "oracle_gain_share": None if ratio is None else (ratio - 100.0) / 20.0,
            "max_gap_m": gap_m,
            "trip_completed": ratio is not None,
        }
        for policy, ratio in ratios.items()
    ]
    return WindowResult(gap_m, gap_m / 60, gap_m / 100, "accelerated", 0.5, rows)


@pytest.mark.slow
def test_the_gap_window_study_joins_the_report_when_present(tiny_run, tmp_path: Path) -> None:
    from ecoacc_codegen.studies.gap_window import StudyOptions, write_study

    copy = tmp_path / "results"
    shutil.copytree(tiny_run["out"], copy)
    assert "## Gap window" not in (copy / "report.md").read_text(encoding="utf-8")
    windows = [
        _window(50.0, {"front": 100.0, "idm": 101.0, "dp1": None, "dp2": None, "oracle": 107.9}),
        _window(300.0, {"front": 100.0, "idm": 101.3, "dp1": 107.8, "dp2": 108.2, "oracle": 114.4}),
    ]
    write_study(windows, StudyOptions(("us06",)), "defaults", copy / "gap_window")
    assert main(["report", "--out", str(copy)]) == 0
    report = (copy / "report.md").read_text(encoding="utf-8")
    section = report.split("## Gap window: what a longer sensor range is worth")[1]
    section = section.split("\n## ")[0]
    assert "| 300 | dp2 | 108.2 (0.41) |" in section
    assert "| 50 | dp1 | trip not completed |" in section and "| 50 | oracle | 107.9 |" in section
    assert "Not in the study: adp, dqn, ddpg" in section
    assert (copy / "gap_window_trip.png").read_bytes().startswith(b"\x89PNG")
    sources = json.loads((copy / "report_sources.json").read_text(encoding="utf-8"))
    assert check_sources(copy, sources) == []


@pytest.mark.slow
def test_the_main_job_runs_the_scenario_suite_into_the_report(tiny_run) -> None:
    out = tiny_run["out"]
    data = json.loads((out / "scenarios" / "scenarios.json").read_text(encoding="utf-8"))
    assert {r["runner"] for r in data["runs"]} == {"python", "c"}  # the export beside Python
    report = (out / "report.md").read_text(encoding="utf-8")
    section = report.split("## Scenarios: cut-ins, stops, dropouts, noise and delays")[1]
    section = section.split("\n## ")[0]
    table = markdown_tables(section)[0]
    assert {row[0] for row in table} == {r["scenario"] for r in data["runs"]}
    first = data["runs"][0]
    row = next(r for r in table if r[0] == first["scenario"])
    if not first["collision"] and first["min_ttc_s"] is not None:
        assert row[2] == f"{first['min_ttc_s']:.1f}"
    sources = json.loads((out / "report_sources.json").read_text(encoding="utf-8"))
    assert check_sources(out, sources) == []


def test_the_report_says_how_the_oracle_priced_its_moves(tiny_run, tmp_path: Path) -> None:
    copy = tmp_path / "results"
    shutil.copytree(tiny_run["out"], copy)
    assert main(["report", "--out", str(copy)]) == 0
    assert "controller model, as the DP" in (copy / "report.md").read_text(encoding="utf-8")
    path = copy / "config.toml"
    config = load_config(path)
    plant = config.replace(oracle=dataclasses.replace(config.oracle, energy="plant"))
    path.write_text(config_to_toml(plant), encoding="utf-8")
    assert main(["report", "--out", str(copy)]) == 0
    assert "as the plant charges them" in (copy / "report.md").read_text(encoding="utf-8")
