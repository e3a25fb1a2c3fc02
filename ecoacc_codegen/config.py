"""One TOML configuration for the whole toolkit, with the paper's values as defaults.

A config file holds any subset of the sections and keys below; what it leaves
out keeps its default. Unknown sections or keys, wrong types and impossible
values are rejected with one line naming the file and the key
(:class:`~ecoacc_codegen.errors.ConfigError`). Relative data-file paths are
resolved against the config file's folder; ``builtin:NAME`` names package data.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import tomli_w

from .cycles import EVALUATION_CYCLES, REVERSED_PREFIX, VALIDATION_CYCLES
from .errors import ConfigError
from .step_api import PLAN_STEPS

Check = Callable[[Any], str | None]


def _positive(value: float) -> str | None:
    return None if value > 0 else "must be > 0"


def _non_negative(value: float) -> str | None:
    return None if value >= 0 else "must be >= 0"


def _fraction(value: float) -> str | None:
    return None if 0 <= value < 1 else "must be in [0, 1)"


def _share(value: float) -> str | None:
    return None if 0 <= value <= 1 else "must be in [0, 1]"


def _slope(value: float) -> str | None:
    return None if abs(value) < math.pi / 4 else "must be a slope in radians with |slope| < pi/4"


def _positive_int(value: int) -> str | None:
    return None if value > 0 else "must be a whole number > 0"


def _non_negative_int(value: int) -> str | None:
    return None if value >= 0 else "must be a whole number >= 0"


def _one_of(choices: tuple[str, ...]) -> Check:
    """A check that a value is one of ``choices``."""
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


def _key(
    default: Any, check: Check | None = None, doc: str = "", hash_neutral: bool = False
) -> Any:
    """A config key: its default, a value check and a one-line description;
    ``hash_neutral``: added after artefacts were keyed, left out of their hashes at its
    default (:data:`HASH_NEUTRAL_DEFAULTS`)."""
    return field(
        default=default, metadata={"check": check, "doc": doc, "hash_neutral": hash_neutral}
    )


@dataclass(frozen=True)
class VehicleConfig:
    """Vehicle parameters (paper, Table "Vehicle parameters")."""

    mass_kg: float = _key(1600.0, _positive, "vehicle mass")
    drag_coefficient: float = _key(0.373, _positive, "aerodynamic drag coefficient C_d")
    frontal_area_m2: float = _key(2.0107, _positive, "frontal area A_f")
    air_density_kgpm3: float = _key(1.2, _positive, "air density rho_a")
    rolling_resistance: float = _key(0.0088, _fraction, "rolling resistance coefficient C_r")
    gravity_mps2: float = _key(9.81, _positive, "gravitational acceleration g")
    gear_ratio: float = _key(7.4, _positive, "final reduction gear ratio gamma")
    wheel_radius_m: float = _key(0.326, _positive, "wheel radius r_w")
    slope_rad: float = _key(0.0, _slope, "road slope alpha (constant)")
    brake_force_max_N: float = _key(12000.0, _positive, "friction brake force limit F_b,max")


@dataclass(frozen=True)
class MotorConfig:
    """Motor data (ADVISOR format) and the controller-model fit."""

    efficiency_map: str = _key(
        "builtin:mc_ac75_efficiency.csv", None, "efficiency over speed_rpm x torque_Nm (CSV)"
    )
    torque_limits: str = _key(
        "builtin:mc_ac75_limits.csv", None, "max motoring/generating torque over speed (CSV)"
    )
    fit_speed_max_mps: float = _key(40.0, _positive, "fit the controller model up to this speed")


@dataclass(frozen=True)
class ConstraintsConfig:
    """Constraints of the optimal control problem (paper section III)."""

    speed_max_mps: float = _key(40.0, _positive, "host speed limit v_max")
    gap_max_m: float = _key(2000.0, _positive, "largest allowed gap")
    gap_max_price_J_per_m: float = _key(
        0.0,
        _non_negative,
        "the DP's far limit: a next gap beyond gap_max_m costs the value at gap_max_m plus this "
        "per metre beyond (0 = beyond is infeasible, the paper's; the oracle keeps it so)",
        hash_neutral=True,
    )
    standstill_gap_m: float = _key(
        0.0, _non_negative, "safety margin d >= d0 + t_h*v: d0 (0 = paper, gap > 0 only)"
    )
    time_gap_s: float = _key(0.0, _non_negative, "safety margin d >= d0 + t_h*v: t_h")
    accel_max_mps2: float = _key(
        0.0,
        _non_negative,
        "comfort: largest acceleration (0 = the car's force limits only)",
        hash_neutral=True,
    )
    decel_max_mps2: float = _key(
        0.0,
        _non_negative,
        "comfort: largest deceleration in normal control at or above low_speed_mps "
        "(0 = the car's force limits only)",
        hash_neutral=True,
    )
    decel_max_low_speed_mps2: float = _key(
        0.0,
        _non_negative,
        "comfort: largest deceleration below low_speed_mps (0 = none)",
        hash_neutral=True,
    )
    jerk_max_mps3: float = _key(
        0.0,
        _non_negative,
        "comfort: largest braking jerk at or above high_speed_mps (0 = no jerk limit)",
        hash_neutral=True,
    )
    jerk_max_low_speed_mps3: float = _key(
        0.0,
        _non_negative,
        "comfort: largest braking jerk at or below low_speed_mps, linear up to high_speed_mps",
        hash_neutral=True,
    )
    low_speed_mps: float = _key(
        5.0,
        _non_negative,
        "comfort: below this speed the low-speed limits apply",
        hash_neutral=True,
    )
    high_speed_mps: float = _key(
        20.0,
        _positive,
        "comfort: from this speed on the braking jerk limit is jerk_max_mps3",
        hash_neutral=True,
    )
    safety_front_decel_mps2: float = _key(
        6.0,
        _non_negative,
        "safety check of every command: the front car may brake this hard at any moment "
        "(0 = no check, the paper)",
        hash_neutral=True,
    )
    safety_host_decel_mps2: float = _key(
        6.0,
        _positive,
        "safety check: the host then brakes this hard to stop behind it",
        hash_neutral=True,
    )
    safety_reaction_s: float = _key(
        0.0,
        _non_negative,
        "safety check: ... reacting this long after the next control step",
        hash_neutral=True,
    )
    safety_gap_error_m: float = _key(
        0.5,
        _non_negative,
        "safety check: the measured gap may be this much too long (the sensor's error bound); "
        "the check keeps it beside d0",
        hash_neutral=True,
    )
    safety_actuator_delay_s: float = _key(
        0.0,
        _non_negative,
        "safety check: a command acts this late (whole control steps); the check judges it "
        "from the speed the commands already sent reach",
        hash_neutral=True,
    )
    safety_measurement_delay_s: float = _key(
        0.0,
        _non_negative,
        "safety check: the gap and front speed are this old when they arrive (whole control "
        "steps); the check takes off what the host drove since",
        hash_neutral=True,
    )


@dataclass(frozen=True)
class SimulationConfig:
    """The closed-loop simulation and its two protocols."""

    time_step_s: float = _key(1.0, _positive, "control and integration step")
    initial_gap_m: float = _key(50.0, _positive, "gap d(0)")
    initial_speed_mps: float = _key(0.0, _non_negative, "host speed v(0)")
    trip_stop_gap_m: float = _key(
        50.0, _positive, "trip protocol: host must stop within this gap of the parked front car"
    )
    trip_timeout_s: float = _key(
        900.0, _positive, "trip protocol: longest extra time after the cycle ends"
    )
    trip_end_decel_mps2: float = _key(
        2.5,
        _positive,
        "trip protocol: where a trace ends in motion, the front car then brakes to rest at this "
        "deceleration (2.5: the lead car of the ISO 22179 full-speed-range ACC stop test)",
        hash_neutral=True,
    )
    plant_substeps: int = _key(
        1, _positive_int, "plant integration steps per control step (the HiL plant uses [hil])"
    )


@dataclass(frozen=True)
class IdmConfig:
    """Intelligent Driver Model (Treiber et al. 2000): the conventional ACC baseline."""

    desired_speed_mps: float = _key(36.0, _positive, "desired (set) speed v0")
    time_headway_s: float = _key(1.5, _positive, "safe time headway T")
    min_gap_m: float = _key(2.0, _positive, "standstill gap s0")
    max_accel_mps2: float = _key(1.5, _positive, "maximum acceleration a")
    comfort_decel_mps2: float = _key(2.0, _positive, "comfortable deceleration b")
    exponent: float = _key(4.0, _positive, "acceleration exponent delta")


def _unit_interval_open(value: float) -> str | None:
    return None if 0 < value < 1 else "must be in (0, 1)"


def _cycle_list(value: tuple[str, ...]) -> str | None:
    return None if value else "must name at least one cycle"


def _training_mode(value: str) -> str | None:
    return None if value in TRAINING_MODES else f"must be one of {', '.join(TRAINING_MODES)}"


TRAINING_MODES = ("all", "leave-one-out", "per-cycle")
DP_SOLVERS = ("sweeps", "accelerated")
#: How DP-II and ADP-Forward predict the front car's next speeds (dp/front_predictor.py).
FRONT_PREDICTORS = ("linear", "hold", "damped", "regression")
#: What a DP move costs (dp/moves.py: priced_step_cost): the controller model's energy or
#: the plant's motor map at the step's mean speed.
MOVE_PRICINGS = ("controller", "plant")
#: The front-car chain DP-I and DP-II look ahead on (dp/markov.py, dp/accel_chain.py).
FRONT_CHAINS = ("speed", "speed-accel")
_TRAINING_HELP = (
    "all: train on train_cycles; leave-one-out: drop the evaluated one; per-cycle: the "
    "evaluated cycle alone"
)


def _front_predictor(value: str) -> str | None:
    return None if value in FRONT_PREDICTORS else f"must be one of {', '.join(FRONT_PREDICTORS)}"


@dataclass(frozen=True)
class DpConfig:
    """DP-Backward value table V(d, v, v_f) and the DP-Forward controllers (paper section V-A)."""

    gap_step_m: float = _key(10.0, _positive, "gap grid step (grid 0 .. gap_max_m)")
    speed_step_mps: float = _key(
        1.0, _positive, "host and front speed grid step (grid 0 .. speed_max_mps)"
    )
    discount: float = _key(
        0.999, _unit_interval_open, "discount factor per step (0.999: a horizon of ~1000 s)"
    )
    gap_weight_W_per_m: float = _key(
        0.0, _non_negative, "gap-keeping term: extra stage cost w * d per second (0 = paper)"
    )
    tolerance_J: float = _key(20.0, _positive, "value iteration stops at this Bellman residual")
    max_iterations: int = _key(5000, _positive_int, "value iteration sweeps at most")
    evaluation_sweeps: int = _key(
        20,
        _positive_int,
        "policy-evaluation sweeps between two greedy improvements (20: the accelerated "
        "solver's fastest; the sweeps solver's tables up to 0.3 used 100)",
    )
    solver: str = _key(
        "accelerated",
        _one_of(DP_SOLVERS),
        "accelerated: the never-seen front speeds solved apart exactly and the error along "
        "the front speed corrected every 10 evaluation sweeps; sweeps: plain modified policy "
        "iteration, the reference (a different table within the tolerance; "
        "docs/studies/dp_solver.md)",
        hash_neutral=True,
    )
    train_cycles: tuple[str, ...] = _key(
        ("hwfet", "us06", "wltc3b"), _cycle_list, "cycles the front-speed Markov chain is fitted to"
    )
    training: str = _key("all", _training_mode, _TRAINING_HELP)
    forward_speed_step_mps: float = _key(
        0.5, _positive, "DP-Forward I: coarse grid of the candidate next speeds"
    )
    forward_refine_step_mps: float = _key(
        0.05, _positive, "DP-Forward I: fine grid, one coarse step either side of the best"
    )
    forward2_speed_step_mps: float = _key(
        0.5, _positive, "DP-Forward II: coarse grid of the candidate speeds of both steps"
    )
    forward2_refine_step_mps: float = _key(
        0.1, _positive, "DP-Forward II: fine grid, one coarse step either side of the best pair"
    )
    front_predictor: str = _key(
        "linear",
        lambda v: (
            None if v in FRONT_PREDICTORS else f"must be one of {', '.join(FRONT_PREDICTORS)}"
        ),
        "DP-II and ADP-Forward: the front car's next speeds; linear: extrapolated from the "
        "last two samples (the paper's); hold: held; damped: the last change times a factor "
        "per step ahead; regression: a least-squares combination of the last four changes "
        "(both fitted on the training cycles; docs/studies/front_speed_prediction.md)",
        hash_neutral=True,
    )
    energy: str = _key(
        "controller",
        _one_of(MOVE_PRICINGS),
        "what the DP table's and DP-I's and DP-II's moves cost: controller, the paper's "
        "controller model; plant, the plant's motor map at the step's mean speed (Python "
        "only: ecoacc-export and ADP keep 'controller'; docs/studies/plant_pricing.md)",
        hash_neutral=True,
    )
    front_chain: str = _key(
        "speed",
        _one_of(FRONT_CHAINS),
        "DP-I and DP-II: the front car's Markov chain of their table; speed: P(v_f+ | v_f), "
        "the paper's; speed-accel: over the front speed and its last change, a 4-D table "
        "solved from the first one (Python only: ecoacc-export keeps 'speed'; "
        "docs/studies/front_speed_prediction.md)",
        hash_neutral=True,
    )
    full_throttle_moves: bool = _key(
        True,
        None,
        "DP moves to the fastest and slowest next speed the force limits allow, beside the grid "
        "speeds (false: grid speeds only, as before 0.2.0; a car slower than one speed step per "
        "step cannot speed up on the grid then)",
        hash_neutral=True,
    )


@dataclass(frozen=True)
class OracleConfig:
    """Oracle DP: time-indexed, the whole front profile known (the bound)."""

    gap_step_m: float = _key(5.0, _positive, "gap grid step")
    speed_step_mps: float = _key(0.5, _positive, "host speed grid step")
    trip_extra_s: float = _key(
        300.0, _non_negative, "trip protocol: horizon after the cycle to reach the parked front car"
    )
    energy: str = _key(
        "controller",
        _one_of(MOVE_PRICINGS),
        "what the oracle's moves cost: controller, the paper's controller model (what the DP "
        "controllers price); plant, the plant's motor map at the step's mean speed (what the "
        "closed loop is charged: a bound on every cycle; the road profile's; "
        "docs/studies/oracle_bound.md)",
    )


def _search_points(value: int) -> str | None:
    return None if value >= 2 else "must be a whole number >= 2 (level 0 spans a range)"


def _activation(value: str) -> str | None:
    return None if value in ACTIVATIONS else f"must be one of {', '.join(ACTIVATIONS)}"


ACTIVATIONS = ("sigmoid", "tanh", "relu")


@dataclass(frozen=True)
class AdpConfig:
    """ADP (paper section V-B): value network fitted to the DP table, N-step look-ahead."""

    hidden_layers: int = _key(3, _positive_int, "hidden layers of the value network (paper: 3)")
    hidden_units: int = _key(
        48,
        _positive_int,
        "units per hidden layer (paper: 70; 48 keeps the ADP step within 1 M instructions)",
    )
    activation: str = _key("sigmoid", _activation, "hidden activation (paper: sigmoid)")
    epochs: int = _key(
        100,
        _positive_int,
        "training epochs (Adam, one-cycle learning rate; 100 on the default 1.2 M-point table: "
        "29,000 steps)",
    )
    batch_size: int = _key(4096, _positive_int, "training batch size")
    learning_rate: float = _key(1e-2, _positive, "peak learning rate")
    holdout_fraction: float = _key(0.1, _fraction, "grid points held out for the RRMSE")
    slope_loss_weight: float = _key(
        10.0,
        _non_negative,
        "weight of the fit to the table's differences between neighbouring gap and speed "
        "points (0: values only)",
    )
    feasible_value_cap: float = _key(
        0.02,
        _unit_interval_open,
        "states whose DP value exceeds this share of the infeasible cost count as infeasible",
    )
    seed: int = _key(
        1, None, "seed of the split, the initial weights and the batches of the first network"
    )
    seeds: int = _key(
        5,
        _positive_int,
        "networks fitted, with seeds seed .. seed + seeds - 1; the one whose ADP-Forward "
        "ranks best on the [validation] cycles and its training cycles driven backwards is "
        "kept (1: the seed's network, no choice)",
    )
    table_speed_refinement: int = _key(
        1,
        _positive_int,
        "the network is fitted to a DP table with the [dp] speed step divided by this "
        "(1, the default: the DP controllers' own table)",
    )
    horizon_steps: int = _key(2, _positive_int, "ADP-Forward look-ahead N (paper: 2)")
    search_points: int = _key(
        5, _search_points, "bounded optimiser: level-0 speed changes per step, all reachable"
    )
    search_levels: int = _key(
        8, _positive_int, "bounded optimiser: levels; each next halves the cell (3 per step)"
    )
    safety_host_decel_mps2: float = _key(
        5.0, _positive, "end state must let the host stop braking this hard behind the front car"
    )
    safety_front_decel_mps2: float = _key(
        4.0, _positive, "... while the front car brakes this hard (a check beside the network's)"
    )


def _float_list(value: tuple[float, ...]) -> str | None:
    if len(value) < 2 or len(set(value)) != len(value):
        return "must list at least two distinct numbers"
    return None if 0.0 in value else "must include 0 (coasting)"


#: Teachers that drive on a DP table of the agent's training cycles.
RL_TABLE_TEACHERS = ("dp1", "dp2")
RL_TEACHERS = (*RL_TABLE_TEACHERS, "idm", "none")


def _rl_teacher_chain(value: str) -> str | None:
    return None if value in ("own", "best") else "must be own or best"


def _rl_teacher(value: str) -> str | None:
    return None if value in RL_TEACHERS else f"must be one of {', '.join(RL_TEACHERS)}"


@dataclass(frozen=True)
class RlConfig:
    """DQN and DDPG (paper section V-C, Tables "Reward table" and "Hyperparameters").

    Defaults differ from the paper where its values did not learn here (README, section
    Reinforcement learning): learning rates 1e-4 / 1e-3 instead of 0.01 (the actor
    saturated), a 100000-transition buffer instead of 5000 (it forgot the rare states),
    3-step returns, exploration noise 0.2, P_m in units of 100 W, and a start from DP-II's
    demonstrations (``teacher``), after which 100 episodes (or 50 min) of SB3 training follow.
    """

    episodes: int = _key(100, _positive_int, "training episodes per agent (paper: 5000)")
    train_cycles: tuple[str, ...] = _key(
        ("hwfet", "us06", "wltc3b"), _cycle_list, "cycles an episode is drawn from"
    )
    training: str = _key("all", _training_mode, _TRAINING_HELP)
    gamma: float = _key(0.99, _unit_interval_open, "discount factor (paper: 0.99)")
    actor_layers: int = _key(2, _positive_int, "DDPG actor hidden layers (paper: 2)")
    actor_units: int = _key(256, _positive_int, "DDPG actor units per layer (paper: 256)")
    critic_layers: int = _key(3, _positive_int, "critic / Q-network hidden layers (paper: 3)")
    critic_units: int = _key(70, _positive_int, "critic / Q-network units per layer (paper: 70)")
    actor_learning_rate: float = _key(1e-4, _positive, "DDPG actor Adam step (paper: 0.01)")
    critic_learning_rate: float = _key(
        1e-3, _positive, "critic / Q-network Adam step (paper: 0.01)"
    )
    buffer_size: int = _key(100000, _positive_int, "replay buffer transitions (paper: 5000)")
    batch_size: int = _key(64, _positive_int, "minibatch (paper: 64)")
    tau: float = _key(0.005, _unit_interval_open, "target smoothing factor (paper: 0.005)")
    learning_starts: int = _key(1000, _positive_int, "random steps before the first update")
    train_freq: int = _key(1, _positive_int, "env steps between updates (one gradient step each)")
    action_noise: float = _key(
        0.2, _non_negative, "DDPG Gaussian exploration noise, share of the action range"
    )
    exploration_fraction: float = _key(
        0.2, _unit_interval_open, "DQN: share of training over which epsilon falls"
    )
    exploration_initial_eps: float = _key(
        0.1, _share, "DQN: first epsilon (1.0 to train from scratch, teacher = none)"
    )
    exploration_final_eps: float = _key(0.02, _fraction, "DQN: final epsilon")
    dqn_force_levels_N: tuple[float, ...] = _key(
        (
            -10000.0,
            -6000.0,
            -3000.0,
            -1500.0,
            -800.0,
            -400.0,
            -200.0,
            0.0,
            200.0,
            400.0,
            600.0,
            800.0,
            1200.0,
            1600.0,
            2400.0,
            3200.0,
            4800.0,
        ),
        _float_list,
        "DQN actions: net wheel force levels (split optimally into F_m, F_b)",
    )
    power_unit_W: float = _key(
        100.0, _positive, "reward's -P_m term in this unit (the paper's table leaves it open)"
    )
    reward_scale: float = _key(
        1e-3, _positive, "reward = scale * (-P_m / power_unit_W + 1000 + 1000), paper's table"
    )
    gap_scale_m: float = _key(100.0, _positive, "observation: gap / this")
    speed_scale_mps: float = _key(20.0, _positive, "observation: host and front speed / this")
    front_accel_scale_mps: float = _key(
        2.0, _positive, "observation: last front-speed change / this"
    )
    reward_baseline: float = _key(
        0.0,
        None,
        "subtracted from every step's reward, and baseline gamma / (1 - gamma) more at a "
        "terminal step: every return shifts by one constant, the optimal policy is the "
        "paper's (2.0: the two bonuses; the values then measure the energy)",
        hash_neutral=True,
    )
    exploring_starts: float = _key(
        0.5,
        _share,
        "share of training episodes that start mid-cycle near the front car (random state)",
    )
    trip_share: float = _key(
        0.5,
        _share,
        "share of training episodes that go on after the cycle until the host has stopped "
        "behind the parked front car (the trip protocol)",
    )
    n_step_returns: int = _key(3, _positive_int, "TD targets over this many steps (SB3 n_steps)")
    teacher: str = _key(
        "dp2",
        _rl_teacher,
        "start from a teacher's demonstrations (DAgger + critic warm-up; not in the paper): "
        "dp1, dp2 (on a DP table of the training cycles), idm (no table: [idm]) or none (from "
        "scratch)",
    )
    teacher_chain: str = _key(
        "best",
        _rl_teacher_chain,
        "the teacher table's front-speed chain: own (the agent's training cycles) or best "
        "(per-cycle agents: own or all train_cycles, whichever teacher drives the cycle better)",
    )
    dagger_rounds: int = _key(
        4, _non_negative_int, "DAgger rounds after the teacher's own runs (the agent drives)"
    )
    dagger_exploring_starts: int = _key(
        3, _non_negative_int, "runs from an exploring start per cycle and DAgger round"
    )
    bc_epochs: int = _key(30, _positive_int, "epochs of each DAgger round's policy fit")
    bc_learning_rate: float = _key(1e-3, _positive, "Adam step of the DAgger policy fit")
    critic_warmup_steps: int = _key(
        5000, _non_negative_int, "TD updates of the critic on the demonstrations before RL"
    )
    teacher_loss_weight: float = _key(
        1.0,
        _non_negative,
        "RL phase: weight of a step on the teacher's labels after each SB3 update "
        "(DQN: DQfD margin, DDPG: actor imitation; 0 = SB3's updates only)",
    )
    actor_q_weight: float = _key(
        0.0,
        _non_negative,
        "DDPG RL phase: TD3+BC's alpha, actor loss = -alpha Q / mean|Q| + teacher_loss_weight "
        "x the teacher's squared error (0 = SB3's -Q, then separate steps on the labels)",
        hash_neutral=True,
    )
    checkpoint_episodes: int = _key(100, _positive_int, "save a checkpoint every so many episodes")
    eval_every_episodes: int = _key(
        25,
        _positive_int,
        "evaluate the greedy policy on the [validation] cycles and the training cycles driven "
        "backwards this often; the best is kept",
    )
    max_training_minutes: float = _key(
        50.0, _positive, "stop training after this wall-clock time even before 'episodes'"
    )
    torch_threads: int = _key(1, _positive_int, "torch CPU threads while training")
    seed: int = _key(0, None, "seed of the agent, the environment and the cycle draw")


#: Frame log formats (python-can's writers): Vector ASCII and binary logging, ASAM MDF 4.
LOG_FORMATS = ("asc", "blf", "mf4")


def _log_format(value: str) -> str | None:
    return None if value in LOG_FORMATS else f"must be one of {', '.join(LOG_FORMATS)}"


def _plan_steps(value: int) -> str | None:
    return None if value in (0, PLAN_STEPS) else f"must be 0 (no plan) or {PLAN_STEPS}"


def _channel_name(value: str) -> str | None:
    ok = 0 < len(value) <= 64 and value.isascii() and value.isprintable()
    return None if ok else "must be a channel name (vcan0, can0, PCAN_USBBUS1, 0, ...)"


def _python_can_name(value: str) -> str | None:
    # the list of python-can's interfaces is checked where the bus opens (hil.runner)
    ok = 0 < len(value) <= 32 and value.isascii() and value.replace("_", "").isalnum()
    return None if ok else "must be a python-can interface name (socketcan, pcan, vector, ...)"


@dataclass(frozen=True)
class HilConfig:
    """HiL over CAN (docs/hil.md): the plant shim, its bus and the ECU process."""

    interface: str = _key(
        "socketcan",
        _python_can_name,
        "python-can interface of the plant shim (socketcan, pcan, vector, kvaser, virtual, ...)",
    )
    channel: str = _key("vcan0", _channel_name, "bus channel (SocketCAN: the network interface)")
    bitrate: int = _key(
        500000,
        _positive_int,
        "bit rate in bit/s, passed to interfaces that set it (not socketcan or virtual)",
    )
    plant_substeps: int = _key(
        10, _positive_int, "plant integration steps per control period (finer than the ECU's)"
    )
    lockstep_timeout_s: float = _key(
        0.1, _positive, "lock-step: longest wait for the command answering a state frame"
    )
    realtime_period_s: float = _key(
        1.0, _positive, "real-time mode: the fixed control period (the deadline of a command)"
    )
    ecu_timeout_s: float = _key(
        3.0, _positive, "ECU: no valid state frame for this long gives the fallback command"
    )
    external_wait_s: float = _key(
        5.0, _positive, "--ecu external: longest wait for the first valid EcoAccCommand"
    )
    log_format: str = _key("asc", _log_format, "frame log format (python-can): asc, blf or mf4")
    plan_steps: int = _key(
        PLAN_STEPS,
        _plan_steps,
        f"command plan: the ECU also sends its commands for the next {PLAN_STEPS} periods "
        "(predicted "
        "states), applied by the plant when a command is missing; 0: hold the last command",
    )


def _validation_cycles(value: tuple[str, ...]) -> str | None:
    if not value:
        return "must name at least one cycle"
    shared = sorted(n for n in value if n.removeprefix(REVERSED_PREFIX) in EVALUATION_CYCLES)
    return f"must not name an evaluation cycle ({', '.join(shared)})" if shared else None


@dataclass(frozen=True)
class ValidationConfig:
    """Where every choice made from closed-loop results is made: never an evaluation cycle."""

    cycles: tuple[str, ...] = _key(
        VALIDATION_CYCLES,
        _validation_cycles,
        "cycles that rank candidates (ADP's seeds, RL's DAgger rounds and checkpoints, a "
        "teacher's chain), trip protocol; never an evaluation or a training cycle",
    )
    reversed_training_cycles: bool = _key(
        True,
        None,
        "a candidate's own training cycles, driven backwards (reversed:NAME), rank it too: "
        "they reach the far gaps that the urban validation cycles do not",
    )


@dataclass(frozen=True)
class Config:
    """The effective configuration."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    motor: MotorConfig = field(default_factory=MotorConfig)
    constraints: ConstraintsConfig = field(default_factory=ConstraintsConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    idm: IdmConfig = field(default_factory=IdmConfig)
    dp: DpConfig = field(default_factory=DpConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    adp: AdpConfig = field(default_factory=AdpConfig)
    rl: RlConfig = field(default_factory=RlConfig)
    hil: HilConfig = field(default_factory=HilConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    source: str = field(default="<defaults>", compare=False)

    def replace(self, **sections: Any) -> Config:
        """A copy with whole sections replaced."""
        return dataclasses.replace(self, **sections)


SECTIONS: dict[str, type] = {
    f.name: f.default_factory  # type: ignore[misc]
    for f in dataclasses.fields(Config)
    if f.name != "source"
}
_TYPES: dict[str, type] = {
    "bool": bool,
    "float": float,
    "str": str,
    "int": int,
    "tuple[str, ...]": tuple,
    "tuple[float, ...]": tuple,
}
_PATH_KEYS = {("motor", "efficiency_map"), ("motor", "torque_limits")}


#: ``--config builtin:NAME`` names a vehicle file shipped in ``data/vehicles/``.
BUILTIN_PREFIX = "builtin:"


#: Package-data folders of the shipped configurations: example vehicles, constraint profiles.
BUILTIN_FOLDERS = ("vehicles", "profiles")


def example_configs() -> dict[str, str]:
    """The shipped configurations (example vehicles, constraint profiles): name -> the first
    line of their comment."""
    out = {}
    for folder_name in BUILTIN_FOLDERS:
        folder = resources.files("ecoacc_codegen") / "data" / folder_name
        for entry in sorted(folder.iterdir(), key=lambda e: e.name):
            if entry.name.endswith(".toml"):
                first = entry.read_text(encoding="utf-8").splitlines()[0]
                out[entry.name.removesuffix(".toml")] = first.lstrip("# ").strip()
    return out


def _builtin_config_path(spec: str) -> Path:
    name = spec.removeprefix(BUILTIN_PREFIX).removesuffix(".toml")
    for folder_name in BUILTIN_FOLDERS:
        folder = resources.files("ecoacc_codegen") / "data" / folder_name
        path = Path(str(folder / f"{name}.toml"))
        if path.is_file():
            return path
    known = ", ".join(example_configs()) or "none"
    raise ConfigError(f"{spec}: no such built-in config (known: {known})")


#: Keys added after artefacts were keyed (``_key(..., hash_neutral=True)``): at their
#: defaults they are left out of every artefact hash (DP tables, ADP networks, RL models),
#: so the existing keys stay valid.
HASH_NEUTRAL_DEFAULTS = {
    (name, f.name): f.default
    for name, cls in SECTIONS.items()
    for f in dataclasses.fields(cls)
    if f.metadata.get("hash_neutral")
}


def hashed_fields(section: str, values: Any) -> dict[str, Any]:
    """A config section as a dict for an artefact hash (hash-neutral defaults left out)."""
    return {
        k: v
        for k, v in dataclasses.asdict(values).items()
        if HASH_NEUTRAL_DEFAULTS.get((section, k), object()) != v
    }


#: The name :func:`config_name` gives the defaults (and any config equal to them).
DEFAULTS_NAME = "<defaults>"


def config_overrides(config: Config) -> dict[str, Any]:
    """``{"section.key": value}`` for every key whose value differs from its default; a data
    file named by path stands for its name and content (``name sha256:...``)."""
    defaults = Config()
    out: dict[str, Any] = {}
    for name in SECTIONS:
        ours, base = getattr(config, name), getattr(defaults, name)
        for fld in dataclasses.fields(ours):
            value = getattr(ours, fld.name)
            if value == getattr(base, fld.name):
                continue
            if (name, fld.name) in _PATH_KEYS and not value.startswith(BUILTIN_PREFIX):
                value = _file_identity(Path(value))
            out[f"{name}.{fld.name}"] = list(value) if isinstance(value, tuple) else value
    return out


def _file_identity(path: Path) -> str:
    try:
        return f"{path.name} sha256:{hashlib.sha256(path.read_bytes()).hexdigest()}"
    except OSError:
        return str(path)


def config_hash(config: Config) -> str:
    """SHA-256 of :func:`config_overrides`: the same for the same values wherever the file
    lies, and for the defaults always the same (keys added later do not change it)."""
    text = json.dumps(config_overrides(config), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def config_name(config: Config) -> str | None:
    """:data:`DEFAULTS_NAME` for the defaults, the file name for a config loaded from a
    file (``my_car.toml``), None for one built otherwise (a mapping)."""
    if config == Config():
        return DEFAULTS_NAME
    source = config.source
    if source.startswith("<") and source.endswith(">"):
        return None
    return Path(source).name


def load_config(path: str | Path | None = None) -> Config:
    """Load a TOML config file over the defaults (``None``: the defaults alone);
    ``builtin:NAME`` loads a shipped example vehicle (:func:`example_configs`)."""
    if path is None:
        return Config()
    path = _config_path(str(path), None)
    raw = _read_toml(path)
    return config_from_mapping(raw, source=str(path), base_dir=path.resolve().parent)


def _config_path(spec: str, base_dir: Path | None) -> Path:
    """A config file's path: ``builtin:NAME``, absolute, or relative to ``base_dir``."""
    if spec.startswith(BUILTIN_PREFIX):
        return _builtin_config_path(spec)
    path = Path(spec)
    return path if base_dir is None or path.is_absolute() else base_dir / path


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is fine
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


#: A config file's top-level key naming the file it starts from (``base = "builtin:road"``).
BASE_KEY = "base"
#: How many ``base`` files may stand behind one another.
MAX_BASE_DEPTH = 8


def config_from_mapping(
    raw: Mapping[str, Any], source: str = "<mapping>", base_dir: Path | None = None
) -> Config:
    """Build a validated config from a nested mapping (as parsed from TOML).

    A top-level ``base`` names a config (a path, relative to ``base_dir``, or
    ``builtin:NAME``) whose keys this mapping's override, section by section.
    """
    raw = _with_base(raw, source, base_dir, depth=0)
    sections: dict[str, Any] = {}
    for name, values in raw.items():
        if name not in SECTIONS:
            raise ConfigError(
                f"{source}: unknown section [{name}] (known: {BASE_KEY}, {', '.join(SECTIONS)})"
            )
        if not isinstance(values, Mapping):
            raise ConfigError(f"{source}: '{name}' must be a table [{name}]")
        sections[name] = _build_section(name, SECTIONS[name], values, source, base_dir)
    config = Config(**sections, source=source)
    _check_across_keys(config, source)
    return config


def _with_base(
    raw: Mapping[str, Any], source: str, base_dir: Path | None, depth: int
) -> dict[str, Any]:
    """``raw`` over the mapping its ``base`` names (recursively), ``base`` removed."""
    raw = dict(raw)
    base = raw.pop(BASE_KEY, None)
    if base is None:
        return raw
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{source}: '{BASE_KEY}' must name a config file or builtin:NAME")
    if depth >= MAX_BASE_DEPTH:
        raise ConfigError(f"{source}: more than {MAX_BASE_DEPTH} nested '{BASE_KEY}' files")
    try:
        path = _config_path(base, base_dir)
        parent = _with_base(_read_toml(path), str(path), path.resolve().parent, depth + 1)
    except ConfigError as exc:
        if depth > 0:
            raise
        raise ConfigError(f"{source}: {BASE_KEY} = {base!r}: {exc}") from None
    merged = {name: dict(values) for name, values in parent.items()}
    for name, values in raw.items():
        if isinstance(values, Mapping) and isinstance(merged.get(name), Mapping):
            merged[name].update(values)
        else:
            merged[name] = values
    return merged


#: The most control steps the safety check's measurement delay may span (its C ring buffer).
MAX_DELAY_STEPS = 8


def _check_across_keys(config: Config, source: str) -> None:
    """Limits that only make sense together: the gap window is open at every speed."""
    c = config.constraints
    widest_margin_m = c.standstill_gap_m + c.time_gap_s * c.speed_max_mps
    if c.gap_max_m <= widest_margin_m:
        raise ConfigError(
            f"{source}: 'constraints.gap_max_m' ({c.gap_max_m:g} m) must exceed the smallest "
            f"gap at the top speed, standstill_gap_m + time_gap_s * speed_max_mps "
            f"({widest_margin_m:g} m)"
        )
    if c.decel_max_low_speed_mps2 > 0.0 and c.decel_max_low_speed_mps2 < c.decel_max_mps2:
        raise ConfigError(
            f"{source}: 'constraints.decel_max_low_speed_mps2' ({c.decel_max_low_speed_mps2:g}) "
            f"must be 0 or at least decel_max_mps2 ({c.decel_max_mps2:g})"
        )
    if (c.jerk_max_mps3 > 0.0) != (c.jerk_max_low_speed_mps3 > 0.0):
        raise ConfigError(
            f"{source}: 'constraints.jerk_max_mps3' and 'jerk_max_low_speed_mps3' must both be "
            "0 (no jerk limit) or both > 0"
        )
    if c.low_speed_mps >= c.high_speed_mps:
        raise ConfigError(
            f"{source}: 'constraints.low_speed_mps' ({c.low_speed_mps:g}) must be below "
            f"high_speed_mps ({c.high_speed_mps:g})"
        )
    for key in ("safety_measurement_delay_s", "safety_actuator_delay_s"):
        _check_whole_steps(source, key, getattr(c, key), config.simulation.time_step_s)
    for section in ("dp", "rl"):
        names = {n.removeprefix(REVERSED_PREFIX) for n in config.validation.cycles}
        trained = sorted(names & set(getattr(config, section).train_cycles))
        if trained:
            raise ConfigError(
                f"{source}: 'validation.cycles' must not name a training cycle of "
                f"'{section}.train_cycles' ({', '.join(trained)})"
            )


def _check_whole_steps(source: str, key: str, value_s: float, dt_s: float) -> None:
    steps = value_s / dt_s
    if abs(steps - round(steps)) > 1e-9 or round(steps) > MAX_DELAY_STEPS:
        raise ConfigError(
            f"{source}: 'constraints.{key}' ({value_s:g} s) must be a whole number of control "
            f"steps of {dt_s:g} s, at most {MAX_DELAY_STEPS}"
        )


def _build_section(
    name: str, cls: type, values: Mapping[str, Any], source: str, base_dir: Path | None
) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key not in fields:
            raise ConfigError(f"{source}: unknown key '{name}.{key}' (known: {', '.join(fields)})")
        value = _coerce(f"{name}.{key}", fields[key], value, source)
        if (name, key) in _PATH_KEYS and base_dir is not None:
            value = _resolve_data_path(value, base_dir)
        kwargs[key] = value
    return cls(**kwargs)


def _coerce(qualified: str, fld: dataclasses.Field, value: Any, source: str) -> Any:
    expected = _TYPES[fld.type] if isinstance(fld.type, str) else fld.type
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if expected is tuple and isinstance(value, list):
        value = _coerce_list(qualified, fld.type == "tuple[float, ...]", value, source)
    if not isinstance(value, expected) or (isinstance(value, bool) and expected is not bool):
        got = type(value).__name__
        want = {tuple: "a list of strings", bool: "true or false"}.get(expected, expected.__name__)
        raise ConfigError(f"{source}: '{qualified}' must be {want}, got {got}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{source}: '{qualified}' must be finite, got {value}")
    check = fld.metadata.get("check")
    problem = check(value) if check else None
    if problem:
        raise ConfigError(f"{source}: '{qualified}' {problem}, got {value}")
    return value


def _coerce_list(qualified: str, numbers: bool, value: list, source: str) -> tuple:
    """A TOML list as a tuple of strings, or of finite floats for a number list."""
    if not numbers:
        if all(isinstance(v, str) for v in value):
            return tuple(value)
        raise ConfigError(f"{source}: '{qualified}' must be a list of strings")
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        floats = tuple(float(v) for v in value)
        if all(math.isfinite(v) for v in floats):
            return floats
    raise ConfigError(f"{source}: '{qualified}' must be a list of finite numbers")


def _resolve_data_path(value: str, base_dir: Path) -> str:
    if value.startswith("builtin:") or Path(value).is_absolute():
        return value
    return str((base_dir / value).resolve())


def config_to_toml(config: Config) -> str:
    """The effective config as TOML text (reloadable with :func:`load_config`)."""
    body = {name: _as_toml_table(getattr(config, name)) for name in SECTIONS}
    return f"# effective ecoacc configuration (source: {config.source})\n" + tomli_w.dumps(body)


def _as_toml_table(section: Any) -> dict[str, Any]:
    items = dataclasses.asdict(section).items()
    return {k: list(v) if isinstance(v, tuple) else v for k, v in items}


def describe_keys() -> list[tuple[str, Any, str]]:
    """(qualified key, default, description) for every config key."""
    rows = []
    for name, cls in SECTIONS.items():
        for fld in dataclasses.fields(cls):
            rows.append((f"{name}.{fld.name}", fld.default, fld.metadata.get("doc", "")))
    return rows
