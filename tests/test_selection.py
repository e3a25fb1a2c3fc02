"""The selection rule: every choice made from closed-loop results reads the validation cycles
and the candidate's own training cycles driven backwards, never an evaluation cycle it was
not trained on (ADP's seed, RL's DAgger round and checkpoint, a teacher's chain)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from coarse_config import COARSE, TINY_ADP, TINY_DAGGER

import ecoacc_codegen.cycles as cycles_module
import ecoacc_codegen.rl.agents as agents_module
import ecoacc_codegen.rl.demonstrations as demonstrations_module
from ecoacc_codegen.adp.artifact import train_adp_model
from ecoacc_codegen.config import config_from_mapping
from ecoacc_codegen.cycles import VALIDATION_CYCLES
from ecoacc_codegen.dp.table import solve_value_table
from ecoacc_codegen.model import build_models
from ecoacc_codegen.rl.agents import train_agent
from ecoacc_codegen.rl.demonstrations import make_teacher


@pytest.fixture
def loaded(monkeypatch):
    """The built-in cycles loaded while the test runs, in order."""
    names: list[str] = []
    original = cycles_module._load_builtin

    def recording(name: str):
        names.append(name)
        return original(name)

    monkeypatch.setattr(cycles_module, "_load_builtin", recording)
    return names


def test_adp_keeps_the_seed_that_drives_the_validation_cycles_best(tmp_path, loaded):
    config = config_from_mapping({**TINY_ADP, "adp": {**TINY_ADP["adp"], "seeds": 2}})
    table = solve_value_table(config, build_models(config), ["us06"], progress=False)
    loaded.clear()
    path, summary = train_adp_model(table, config, tmp_path, progress=False)
    assert loaded and set(loaded) == {*VALIDATION_CYCLES, "us06"}  # reversed:us06 loads it
    selection = summary["selection"]
    scores = [c["score"] for c in selection["candidates"]]
    assert [c["seed"] for c in selection["candidates"]] == [1, 2]
    assert selection["chosen_seed"] == 1 + int(np.argmax(scores))
    assert summary["metadata"]["seed"] == selection["chosen_seed"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".onnx") == [path.name]
    alone = {**TINY_ADP["adp"], "seeds": 1, "seed": selection["chosen_seed"]}
    single, _ = train_adp_model(
        table, config_from_mapping({**TINY_ADP, "adp": alone}), tmp_path / "alone", False
    )
    weights = [onnx.numpy_helper.to_array(t) for t in onnx.load(path).graph.initializer]
    again = [onnx.numpy_helper.to_array(t) for t in onnx.load(single).graph.initializer]
    assert all(np.array_equal(a, b) for a, b in zip(weights, again, strict=True))


def test_no_evaluation_cycle_ranks_an_rl_round_or_checkpoint(tmp_path, monkeypatch, loaded):
    rl = {
        **TINY_DAGGER,
        "episodes": 2,
        "eval_every_episodes": 1,
        "learning_starts": 50,
        "critic_units": 16,
        "actor_units": 16,
    }
    config = config_from_mapping({**COARSE, "rl": rl})
    ranked: list[tuple[str, ...]] = []
    original = agents_module.evaluate_greedy

    def recording(agent, env, front):
        ranked.append(tuple(c.name for c in env.cycles))
        return original(agent, env, front)

    monkeypatch.setattr(agents_module, "evaluate_greedy", recording)
    result = train_agent("dqn", config, ("hwfet",), 2, progress=False, tables_dir=tmp_path)
    assert len(ranked) >= 6  # the DAgger rounds, the RL phase's evaluations and its end
    ranking = (*VALIDATION_CYCLES, "reversed:hwfet")
    # scored on the ranking cycles; its own training cycle only to be driven clean
    assert set(ranked) == {ranking, ("hwfet",)}
    assert result.evaluations and all(
        [c["cycle"] for c in e["cycles"]] == list(ranking)
        and [c["cycle"] for c in e["training_cycles"]] == ["hwfet"]
        for e in result.evaluations
    )
    assert not set(loaded) & {"us06", "wltc3b"}  # evaluation cycles it was not trained on


def test_a_teachers_chain_is_chosen_on_the_validation_cycles(tmp_path, monkeypatch, loaded):
    config = config_from_mapping({**COARSE, "rl": {"training": "per-cycle"}})
    models = build_models(config)
    ranked: list[str] = []  # the cycles loaded while a candidate chain is scored
    original = demonstrations_module.validation_score

    def recording(make_policy, models, config, training_cycles):
        start = len(loaded)
        figures = original(make_policy, models, config, training_cycles)
        ranked.extend(loaded[start:])
        return figures

    monkeypatch.setattr(demonstrations_module, "validation_score", recording)
    teacher = make_teacher(config, models, ("us06",), tmp_path, progress=False)
    assert set(teacher.candidates) == {"us06", "+".join(config.rl.train_cycles)}
    assert sorted(ranked) == sorted(2 * (*VALIDATION_CYCLES, "us06"))  # and reversed:us06
    chosen = max(teacher.candidates, key=teacher.candidates.get)
    assert "+".join(teacher.chain_cycles) == chosen
