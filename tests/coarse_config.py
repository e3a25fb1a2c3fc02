"""Config mappings that solve in seconds: for tests of behaviour, not of the figures."""

from __future__ import annotations

#: A coarse DP grid (40 m x 2 m/s) with a short horizon, and a coarse oracle grid.
COARSE = {
    "dp": {
        "gap_step_m": 40.0,
        "speed_step_mps": 2.0,
        "tolerance_J": 50.0,
        "discount": 0.99,
        "evaluation_sweeps": 15,
    },
    "oracle": {"gap_step_m": 10.0, "speed_step_mps": 1.0},
}

#: COARSE plus a small value network fitted to the DP controllers' own table (no finer
#: one), one seed (no choice in closed loop); a coarse grid blurs the infeasibility barrier
#: wide, so every DP-feasible state counts as feasible.
TINY_ADP = {
    **COARSE,
    "adp": {
        "epochs": 30,
        "hidden_units": 24,
        "batch_size": 1024,
        "feasible_value_cap": 0.4,
        "table_speed_refinement": 1,
        "seeds": 1,
    },
}

#: One short DAgger round (the teacher's runs, then one of the agent's) and a short critic
#: warm-up: RL tests prove the teacher's path works, they do not learn to drive.
TINY_DAGGER = {
    "dagger_rounds": 1,
    "dagger_exploring_starts": 0,
    "bc_epochs": 2,
    "critic_warmup_steps": 50,
}
