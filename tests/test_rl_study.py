"""``ecoacc rl study``: models over seeds, their statistics and the figure (tiny training)."""

from __future__ import annotations

import json
import math

import pytest
from coarse_config import COARSE
from test_rl import TINY_RL, _toml

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.studies.rl_seeds import (
    _objective_beat_dagger,
    describe,
    markdown,
    summarise,
)


def test_describe_gives_the_sample_statistics_and_skips_missing_values():
    assert describe([1.0, None, 2.0, 3.0]) == {"mean": 2.0, "std": 1.0, "min": 1.0, "max": 3.0}
    assert describe([4.0]) == {"mean": 4.0, "std": 0.0, "min": 4.0, "max": 4.0}
    assert describe([None]) == {"mean": None, "std": None, "min": None, "max": None}


def test_summarise_counts_the_seeds_whose_rl_phase_beat_dagger():
    runs = [
        {
            "algo": "dqn",
            "cycle": "us06",
            "ratio_vs_front_pct": r,
            "oracle_gain_share": s,
            "collisions": 0,
            "rl_beat_dagger": beat,
        }
        for r, s, beat in ((110.0, 0.5, True), (112.0, 0.7, False), (114.0, 0.6, True))
    ]
    (row,) = summarise(runs)
    assert row["seeds"] == 3 and row["rl_beat_dagger"] == 2 and row["with_teacher"] == 3
    assert row["ratio_vs_front_pct"]["mean"] == pytest.approx(112.0)
    assert row["oracle_gain_share"]["max"] == pytest.approx(0.7)


def _trips(ratio: float) -> dict:
    run = {"cycle": "us06", "completed_share": 1.0, "ended_by": "trip done", "km_per_kWh": 9.0}
    return {"training_cycles": [{**run, "ratio_to_front": ratio, "trip_ratio_to_front": ratio}]}


def _report(kept_episode: int, kept_ratio: float) -> dict:
    """A model report whose DAgger clone drove its training trip at 1.2 of the front car."""
    return {
        "pretraining": {"best_round": 1, "rounds": [{}, {"greedy": _trips(1.2)}]},
        "training": {"best_evaluated_episode": kept_episode},
        "evaluations": [{"episode": 0, **_trips(1.0)}, {"episode": 10, **_trips(kept_ratio)}],
    }


def test_the_training_objective_is_read_from_the_recorded_training_trips():
    assert _objective_beat_dagger(_report(10, 1.25)) is True
    assert _objective_beat_dagger(_report(10, 1.15)) is False  # ranked first, drove worse
    assert _objective_beat_dagger(_report(0, 1.25)) is False  # the clone was kept
    older = {**_report(10, 1.25), "pretraining": {"best_round": 1, "rounds": [{}, {}]}}
    assert _objective_beat_dagger(older) is None  # trained before the measurement
    assert _objective_beat_dagger({**older, "pretraining": None}) is None  # no teacher


@pytest.mark.slow
def test_rl_study_trains_each_seed_and_reports_the_spread(tmp_path, capsys):
    mapping = {
        **TINY_RL,
        "oracle": COARSE["oracle"],
        "rl": {**TINY_RL["rl"], "train_cycles": ["hwfet", "us06"], "seed": 3},
    }
    config = tmp_path / "tiny.toml"
    config.write_text(_toml(mapping))
    out, artifacts = tmp_path / "study", tmp_path / "artifacts"
    argv = ["rl", "study", "--algo", "dqn,ddpg", "--seeds", "2", "--episodes", "2", "-q"]
    argv += ["--config", str(config), "--out", str(out), "--artifacts", str(artifacts)]
    assert main(argv) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    study = json.loads((out / "rl_study.json").read_text())
    assert study["seeds"] == [3, 4] and study["episodes"] == 2
    models = sorted(p.name for p in (artifacts / "rl").glob("*.onnx"))
    assert len(models) == 4, "two algorithms x two seeds, one all-cycles model each"
    assert {(r["algo"], r["seed"], r["cycle"]) for r in study["runs"]} == {
        (a, s, c) for a in ("dqn", "ddpg") for s in (3, 4) for c in ("hwfet", "us06")
    }
    for row in study["summary"]:
        runs = [r for r in study["runs"] if (r["algo"], r["cycle"]) == (row["algo"], row["cycle"])]
        ratios = [r["ratio_vs_front_pct"] for r in runs]
        stats = row["ratio_vs_front_pct"]
        assert stats["mean"] == pytest.approx(sum(ratios) / 2)
        assert stats["std"] == pytest.approx(abs(ratios[0] - ratios[1]) / math.sqrt(2))
        assert stats["min"] == min(ratios) and stats["max"] == max(ratios)
        share = row["oracle_gain_share"]
        assert share["min"] <= share["mean"] <= share["max"] < 1.0 + 1e-9
        assert row["with_teacher"] == 2
    reports = [json.loads((artifacts / "rl" / m).with_suffix(".json").read_text()) for m in models]
    beat = sum(r["training"]["best_evaluated_episode"] > 0 for r in reports)
    assert sum(row["rl_beat_dagger"] for row in study["summary"]) == 2 * beat, "2 cycles each"
    stems = {m.removesuffix(".onnx") for m in models}
    assert {r["model"] for r in study["runs"]} == stems
    assert {r["toolkit_version"] for r in study["runs"]} == {
        reports[0]["metadata"]["toolkit_version"]
    }
    assert (out / "rl_study.png").stat().st_size > 10_000
    assert "±" in printed and "rl_study.png" in (out / "rl_study.md").read_text()
    # a second run finds every model: nothing is trained again
    stamps = {m: (artifacts / "rl" / m).stat().st_mtime_ns for m in models}
    summary = tmp_path / "rl_seeds.json"
    assert main([*argv, "--summary", str(summary)]) == 0
    assert {m: (artifacts / "rl" / m).stat().st_mtime_ns for m in models} == stamps
    (entry,) = json.loads(summary.read_text())["studies"]  # the statistics, not the runs
    assert entry["summary"] == study["summary"] and "runs" not in entry
    assert entry["first_seed_models"] == sorted(
        r["model"] for r in study["runs"] if r["seed"] == 3 and r["cycle"] == "hwfet"
    )


def test_rl_study_rejects_bad_arguments(capsys):
    assert main(["rl", "study", "--algo", "ppo", "--seeds", "2"]) == 2
    assert "unknown algorithm 'ppo'" in capsys.readouterr().err
    assert main(["rl", "study", "--algo", "dqn", "--seeds", "0"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err


def test_the_study_says_when_its_models_come_from_different_toolkit_versions():
    def run(seed, version):
        return {
            "algo": "dqn",
            "seed": seed,
            "cycle": "us06",
            "ratio_vs_front_pct": 110.0,
            "oracle_gain_share": 0.5,
            "collisions": 0,
            "rl_beat_dagger": False,
            "toolkit_version": version,
        }

    study = {"protocol": "all-cycles", "eval_protocol": "trip", "seeds": [0, 1, 2], "episodes": 100}
    study["runs"] = [run(0, "0.1.0"), run(1, "0.2.0"), run(2, "0.2.0")]
    study["summary"] = summarise(study["runs"])
    assert "Models trained by toolkit 0.1.0 (seeds 0); 0.2.0 (seeds 1, 2)." in markdown(study)
    study["runs"] = [run(0, "0.2.0"), run(1, "0.2.0")]
    assert "Models trained by toolkit" not in markdown(study)
