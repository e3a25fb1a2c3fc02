"""``EcoAccEnv``: the Eco-ACC problem as a gymnasium environment (paper section V-C).

The dynamics are the simulator's own (:func:`..simulation.vehicle_step.step_vehicle`,
the plant's limits and energy), the front vehicle drives a cycle drawn from the
training set at every reset, and the episode is the paper protocol's run or, for a
share ``rl.trip_share`` of episodes, the trip protocol's (after the cycle the front car
stays parked until the host has stopped behind it; a cycle that ends in motion brakes to
rest first, as in the simulator).

- Observation (scaled, see :class:`ObservationScaling`): gap, host speed, front
  speed and the front speed's last change (what DP-II and ADP extrapolate from;
  without it the front car's acceleration is not observable from one sample).
- Action: ``continuous`` (DDPG) is the paper's (F_m, F_b) in [-1, 1]^2 with
  ``F_m = a0 * F_bar`` and ``F_b = max(a1, 0) * F_b,max`` (a dead band, so the
  actor can release the brake exactly); ``discrete`` (DQN) picks a net wheel
  force level that the simulator splits optimally into (F_m, F_b).
- Reward, the paper's table times ``reward_scale``: ``-P_m`` (plant battery
  power in units of ``power_unit_W``; regeneration earns), ``+1000`` while
  ``0 < d < 2000`` after the step, ``+1000`` while the commanded ``F_m F_b <= 0``.
  The paper does not state P_m's unit, and it decides what is learnt: in watts
  a step at 10 kW costs 10000 against 2000 of bonus, so ending the episode
  early (falling 2000 m behind) pays best; in kilowatts energy is 0.5 % of the
  reward and drowns in the critic's error. The default unit, 100 W, keeps
  following worth far more than it costs (a step at 10 kW costs 100 against
  2000) while energy is still learnt; the default scale 1e-3 makes each bonus
  1 per step.
- A collision (gap at or below the safety margin) or a gap above ``gap_max_m``
  terminates; the end of the cycle truncates, or in a trip episode the host at rest
  within ``trip_stop_gap_m`` of the parked car (a state it could hold for ever at no
  cost, so it is bootstrapped, not terminal) or ``trip_timeout_s`` after the cycle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from ..config import Config, RlConfig
from ..cycles import DriveCycle, load_cycle
from ..model import Models, build_models
from ..simulation.comfort import CommandLayer, gap_margin_m, has_command_layer
from ..simulation.policy import MotorBrake, NetForce, Observation, to_motor_brake
from ..simulation.simulator import front_profile, front_speeds
from ..simulation.trip import trip_done
from ..simulation.vehicle_step import step_vehicle

ENV_ID = "EcoAcc-v0"
#: The paper's bonuses per step (Table "Reward table"), before scaling.
GAP_BONUS = 1000.0
SPLIT_BONUS = 1000.0
#: Observation clip of the front-speed change (in scaled units): a jump in a trace.
FRONT_CHANGE_CLIP = 10.0


@dataclass(frozen=True)
class ObservationScaling:
    """Physical measurements -> network inputs: ``obs = measurement / scale``."""

    gap_m: float
    speed_mps: float
    front_change_mps: float

    @classmethod
    def from_config(cls, rl: RlConfig) -> ObservationScaling:
        return cls(rl.gap_scale_m, rl.speed_scale_mps, rl.front_accel_scale_mps)

    @property
    def divisors(self) -> np.ndarray:
        return np.array([self.gap_m, self.speed_mps, self.speed_mps, self.front_change_mps])

    def scale(self, gap_m: float, speed: float, front: float, front_change: float) -> np.ndarray:
        raw = np.array([gap_m, speed, front, front_change]) / self.divisors
        return raw.astype(np.float32)


#: Physical inputs of every RL model, in order (ONNX input ``obs``).
OBSERVATION_NAMES = ("gap_m", "speed_mps", "front_speed_mps", "front_speed_change_mps")


@dataclass(frozen=True)
class ContinuousActions:
    """DDPG's action decoding: [-1, 1]^2 -> (F_m, F_b) in newtons."""

    motor_force_scale_N: float
    brake_force_max_N: float

    def decode(self, action: np.ndarray) -> MotorBrake:
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        return MotorBrake(
            float(a[0]) * self.motor_force_scale_N, max(float(a[1]), 0.0) * self.brake_force_max_N
        )


@dataclass(frozen=True)
class DiscreteActions:
    """DQN's action decoding: index -> net wheel force level (newtons)."""

    levels_N: tuple[float, ...]

    def decode(self, action: int) -> NetForce:
        return NetForce(float(self.levels_N[int(action)]))


def action_decoder(kind: str, models: Models, config: Config):
    if kind == "continuous":
        return ContinuousActions(
            models.controller.fit.force_bar_N, models.vehicle.brake_force_max_N
        )
    if kind == "discrete":
        return DiscreteActions(tuple(sorted(config.rl.dqn_force_levels_N)))
    raise ValueError(f"action kind must be 'continuous' or 'discrete', not {kind!r}")


class EcoAccEnv(gym.Env):
    """Follow the front vehicle of a drive cycle using as little battery energy as possible."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        config: Config | None = None,
        cycles: Sequence[str] | None = None,
        action_kind: str = "continuous",
        models: Models | None = None,
    ) -> None:
        self.config = config or Config()
        self.models = models or build_models(self.config)
        names = tuple(cycles) if cycles else self.config.rl.train_cycles
        self.cycles: list[DriveCycle] = [
            load_cycle(name).resample(self.config.simulation.time_step_s) for name in names
        ]
        self.action_kind = action_kind
        self.decoder = action_decoder(action_kind, self.models, self.config)
        self.scaling = ObservationScaling.from_config(self.config.rl)
        limits = self._observation_limits()
        self.observation_space = gym.spaces.Box(-limits, limits, dtype=np.float32)
        self.observation_space.low[:3] = 0.0
        if action_kind == "continuous":
            self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        else:
            self.action_space = gym.spaces.Discrete(len(self.decoder.levels_N))
        # the profile's comfort limits and safety check on every action (None: the paper's)
        dt = self.config.simulation.time_step_s
        constraints = self.config.constraints
        self.layer = (
            CommandLayer(self.models, constraints, dt) if has_command_layer(constraints) else None
        )
        self._cycle = self.cycles[0]
        self._front = self._cycle  # the front car's profile this episode (parked after it)
        self._k = 0
        self._gap = self._speed = 0.0
        self._previous_front = 0.0
        self._trip = False

    def _observation_limits(self) -> np.ndarray:
        c, s = self.config.constraints, self.scaling
        return np.array(
            [
                c.gap_max_m / s.gap_m,
                c.speed_max_mps / s.speed_mps,
                c.speed_max_mps / s.speed_mps,
                FRONT_CHANGE_CLIP,
            ],
            dtype=np.float32,
        )

    @property
    def cycle_name(self) -> str:
        return self._cycle.name

    @property
    def speed_mps(self) -> float:
        return self._speed

    def measurement(self) -> Observation:
        """What a controller measures now, in physical units (a teacher's input)."""
        dt = self.config.simulation.time_step_s
        front = front_speeds(self._front, self._k)[0]
        return Observation(self._k * dt, self._gap, self._speed, front)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a run; ``options={"cycle": NAME}`` picks the cycle, else one is drawn;
        ``options={"exploring_start": bool}`` forces or forbids a mid-cycle start (else a
        share ``rl.exploring_starts`` of episodes get one); ``options={"trip": bool}``
        likewise for going on after the cycle (``rl.trip_share``)."""
        super().reset(seed=seed)
        wanted = (options or {}).get("cycle")
        if wanted is not None:
            matches = [c for c in self.cycles if c.name == wanted]
            if not matches:
                raise ValueError(f"cycle {wanted!r} is not in this environment's set")
            self._cycle = matches[0]
        else:
            self._cycle = self.cycles[int(self.np_random.integers(len(self.cycles)))]
        sim = self.config.simulation
        self._k, self._gap, self._speed = 0, sim.initial_gap_m, sim.initial_speed_mps
        explore = (options or {}).get("exploring_start")
        if explore is None:
            explore = self.np_random.random() < self.config.rl.exploring_starts
        if explore:
            self._exploring_start()
        trip = (options or {}).get("trip")
        self._trip = bool(
            self.np_random.random() < self.config.rl.trip_share if trip is None else trip
        )
        self._front = front_profile(self._cycle, self.config, "trip" if self._trip else "paper")
        self._previous_front = float(self._cycle.speed_mps[max(self._k - 1, 0)])
        if self.layer is not None:
            self.layer.reset()
        return self._observation(), {"cycle": self._cycle.name}

    def _exploring_start(self) -> None:
        """Start somewhere in the cycle, close behind the front car at about its speed.

        From the cycle's start a random policy rarely ever follows at speed; these
        starts put the states that matter in the replay buffer early.
        """
        trace = self._cycle.speed_mps
        self._k = int(self.np_random.integers(0, max(trace.size - 60, 1)))
        front = float(trace[self._k])
        speed_max = self.config.constraints.speed_max_mps
        self._speed = float(np.clip(front + self.np_random.normal(0.0, 2.0), 0.0, speed_max))
        self._gap = float(self.np_random.uniform(5.0, 120.0))

    def _observation(self) -> np.ndarray:
        front = front_speeds(self._front, self._k)[0]
        obs = self.scaling.scale(self._gap, self._speed, front, front - self._previous_front)
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        cfg, dt = self.config, self.config.simulation.time_step_s
        command = self.decoder.decode(action)
        if self.layer is not None:
            command = self.layer.apply(self.measurement(), command, False)[0]
        motor, brake = to_motor_brake(self.models, command, self._speed, dt)
        result = step_vehicle(
            self.models, self._speed, motor, brake, dt, cfg.constraints.speed_max_mps
        )
        front, front_next = front_speeds(self._front, self._k)
        self._gap += 0.5 * (front + front_next) * dt - result.distance_m
        self._speed = result.speed_next_mps
        self._previous_front = front
        self._k += 1
        collided = self._gap <= float(gap_margin_m(cfg.constraints, self._speed))
        lost = self._gap > cfg.constraints.gap_max_m
        reward = self._reward(result.plant_energy_J / dt, motor * brake <= 0.0, collided or lost)
        parked = self._parked_behind()
        truncated = bool((parked or self._run_over()) and not (collided or lost))
        info = {
            "cycle": self._cycle.name,
            "plant_energy_J": result.plant_energy_J,
            "distance_m": result.distance_m,
            "collision": bool(collided),
            "gap_lost": bool(lost),
            "trip_done": bool(parked and not (collided or lost)),
        }
        return self._observation(), reward, bool(collided or lost), truncated, info

    def _parked_behind(self) -> bool:
        """A trip episode's goal: the front car parked, the host at rest behind it."""
        sim, parked_from = self.config.simulation, self._front.speed_mps.size - 1
        at_goal = trip_done(self._speed, self._gap, sim.trip_stop_gap_m)
        return self._trip and self._k >= parked_from and at_goal

    def _run_over(self) -> bool:
        """The cycle's end, or in a trip episode the trip's time-out after it."""
        sim, cycle_end = self.config.simulation, self._cycle.speed_mps.size - 1
        extra = math.ceil(sim.trip_timeout_s / sim.time_step_s) if self._trip else 0
        return self._k >= max(cycle_end + extra, self._front.speed_mps.size - 1)

    @property
    def trip(self) -> bool:
        """Whether this episode goes on after the cycle (the trip protocol)."""
        return self._trip

    def _reward(self, power_W: float, split_ok: bool, gap_out: bool) -> float:
        """The paper's reward, less ``[rl] reward_baseline`` (:func:`baseline_shift`)."""
        rl = self.config.rl
        energy_term = -power_W / rl.power_unit_W
        raw = energy_term + (0.0 if gap_out else GAP_BONUS) + (SPLIT_BONUS if split_ok else 0.0)
        return float(rl.reward_scale * raw - baseline_shift(rl.reward_baseline, rl.gamma, gap_out))


def baseline_shift(baseline: float, gamma: float, terminal: bool) -> float:
    """What a step's reward gives up for a constant ``baseline``: the baseline itself, and at a
    terminal step also the baselines it would have earned for ever after
    (``gamma * baseline / (1 - gamma)``). Every return, terminated or not, then falls by the
    same ``baseline / (1 - gamma)``: the optimal policy and every advantage are the paper's,
    and the values are the energy's and the bonuses' lost share instead of about 200."""
    after = gamma * baseline / (1.0 - gamma) if terminal else 0.0
    return baseline + after


def register_env() -> None:
    """Register :class:`EcoAccEnv` as ``EcoAcc-v0`` (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="ecoacc_codegen.rl.env:EcoAccEnv")
