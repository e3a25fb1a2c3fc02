"""The RL phase improves on its teacher's clone where the problem is small.

The documented small problem (docs/studies/rl_phase_files/small_problem.toml: one 301 s
recorded trip, IDM as the teacher, small networks) with TD3+BC's actor loss: some RL
checkpoint ranks above the DAgger clone on the ranking cycles and is kept, and it is better
than the clone on its training trips too (both measures of docs/studies/rl_protocols.md).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from ecoacc_codegen.config import config_from_mapping
from ecoacc_codegen.rl.agents import train_agent

SMALL_PROBLEM = Path(__file__).parents[1] / "docs/studies/rl_phase_files/small_problem.toml"


@pytest.mark.slow
def test_the_rl_phase_improves_on_its_clone_on_the_small_problem(tmp_path):
    config = config_from_mapping(tomllib.loads(SMALL_PROBLEM.read_text(encoding="utf-8")))
    config = config.replace(rl=dataclasses.replace(config.rl, actor_q_weight=2.5))
    result = train_agent(
        "ddpg",
        config,
        config.rl.train_cycles,
        config.rl.episodes,
        progress=False,
        tables_dir=tmp_path,
    )
    clone = result.evaluations[0]
    kept = next(e for e in result.evaluations if e["episode"] == result.best_episode)
    assert result.best_episode > 0, "the RL phase never ranked above its DAgger clone"
    # the clone is the kept DAgger round: episode 0's evaluation is the same policy
    assert result.objective["dagger_clone"] == pytest.approx(clone["objective"])
    assert kept["score"] > clone["score"]
    assert result.objective["kept"] > result.objective["dagger_clone"]
