"""A small deterministic driving task without the simulator (``env.kind=fake``).

It keeps the contract of :class:`~dreamer_sac.envs.driving.MetaDriveCCEnv` -- the same
observation dict (uint8 image ``(C, S, S)``, float32 vector in [-1, 1]), the 2-D action
(steering, throttle) in [-1, 1], the three reward parts ``r_eff``, ``r_lane``, ``r_term`` in
``info`` (their sum is the reward), termination on arrival or leaving the road, truncation at
``env.horizon``, the scenario sets and the same ``info`` keys -- so every algorithm, the replay,
the trainer, checkpoints and the evaluation run on it in seconds. It is for tests and for
learning regression checks; it says nothing about driving.

The task: a straight road ``ROAD_LENGTH`` metres long, lateral offset ``y`` in lane half-widths
(|y| > 1 leaves the road), speed ``v`` in m/s. Each scenario (map seed) has a constant drift
``d`` that pushes the car sideways in proportion to its speed, so steering must counter it::

    v' = clip(v + ACCEL * throttle, 0, V_MAX)
    y' = y + STEER * steering + d * v' / V_MAX
    x' = x + v' * DT
    r_eff  = beta_d * (x' - x) + beta_s * v' / V_MAX           (progress and speed, as paper Eq. 3)
    r_lane = -beta_c * |y'|                                   (as paper Eq. 4)
    r_term = +success_reward on x' >= ROAD_LENGTH, -out_of_road_penalty on |y'| > 1, else 0 (Eq. 5)

Full throttle with the right counter-steer arrives in about 13 decisions (return ~ 70); a
uniformly random policy drifts at low speed and mostly leaves the road or times out.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import gymnasium as gym
import numpy as np

from dreamer_sac.envs.config import EnvConfig, ScenarioSet, as_scenario_set
from dreamer_sac.envs.rewards import DEFAULT_REWARD_PARTS

__all__ = ["FakeDrivingEnv", "ROAD_LENGTH"]

ROAD_LENGTH = 50.0  # metres
V_MAX = 10.0  # m/s
ACCEL = 2.5  # m/s per decision at full throttle
STEER = 0.25  # lane half-widths per decision at full steering
DT = 0.4  # seconds per decision (MetaDrive's 20 x 0.02 s)
MAX_DRIFT = 0.12  # |d| of the most drifting scenario, lane half-widths per decision at V_MAX
START_END_MARGIN = 10.0  # a random start (env.random_start) is at most ROAD_LENGTH - this metres along


class FakeDrivingEnv(gym.Env):
    """Simulator-free stand-in with MetaDriveCCEnv's interface; deterministic per (seed, actions)."""

    metadata = {"render_modes": ["rgb_array"]}
    # the reward parts every step's info carries (r_eff, r_lane: MSE heads; r_term: two-hot head);
    # the replay columns, the world model's reward heads and the evaluation sums follow this
    reward_parts = DEFAULT_REWARD_PARTS

    def __init__(self, config: Optional[EnvConfig] = None, scenarios: "str | ScenarioSet" = "train"):
        cfg = config or EnvConfig()
        self.cfg = cfg
        scenario_set = as_scenario_set(scenarios)
        self.scenarios = scenario_set
        self.scenario_set = scenario_set.name
        self.start_seed, self.num_scenarios = scenario_set.start_seed, scenario_set.num_scenarios
        self.observation_space = gym.spaces.Dict({
            "image": gym.spaces.Box(0, 255, cfg.image_shape, dtype=np.uint8),
            "vector": gym.spaces.Box(-1.0, 1.0, (cfg.vector_dim,), dtype=np.float32),
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.scenario: Optional[int] = None
        self._x = self._y = self._v = self._drift = self._start_m = 0.0
        self._t = 0

    # ------------------------------------------------------------------ helpers
    def _drift_of(self, map_seed: int) -> float:
        return float(np.random.default_rng(map_seed).uniform(-MAX_DRIFT, MAX_DRIFT))

    def _obs(self) -> Dict[str, np.ndarray]:
        C, H, W = self.cfg.image_shape
        image = np.zeros((C, H, W), dtype=np.uint8)
        image[0, :, W // 8: W - W // 8] = 255  # the road
        col = int(np.clip(round((self._y + 1.0) / 2.0 * (W - 1)), 0, W - 1))
        lo, hi = max(0, col - 1), min(W, col + 2)
        if C > 1:
            image[1, H // 2 - 2: H // 2 + 2, lo:hi] = 255  # the car, at its lateral offset
        if C > 2:  # the road ahead shifts with the drift
            shift = int(round(self._drift / MAX_DRIFT * W / 4))
            image[2, : H // 2, max(0, W // 2 + shift - 1): W // 2 + shift + 1] = 255
        if C > 3:
            image[3, H - 1 - int((H - 1) * min(self._x / ROAD_LENGTH, 1.0)):, :2] = 255  # progress bar
        vector = np.zeros(self.cfg.vector_dim, dtype=np.float32)
        head = [np.clip(self._y, -1, 1), self._v / V_MAX, min(self._x / ROAD_LENGTH, 1.0), self._drift / MAX_DRIFT]
        vector[: min(4, len(vector))] = head[: len(vector)]
        return {"image": image, "vector": vector}

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        index = self.scenario = self.scenarios.pick(self.np_random, options)
        start = self.scenarios.start(self.np_random, self.cfg.random_start, options)
        self._drift = self._drift_of(self.start_seed + index)
        self._start_m = 0.0 if start is None else start * (ROAD_LENGTH - START_END_MARGIN)
        self._x, self._y, self._v, self._t = self._start_m, 0.0, 0.0, 0
        return self._obs(), {"scenario": index, "map_seed": self.start_seed + index,
                             "route_length": ROAD_LENGTH - self._start_m, "start_m": self._start_m}

    def step(self, action):
        cfg = self.cfg
        steer, throttle = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        v = float(np.clip(self._v + ACCEL * throttle, 0.0, V_MAX))
        y = self._y + STEER * steer + self._drift * v / V_MAX
        x = self._x + v * DT
        progress = x - self._x
        self._x, self._y, self._v, self._t = x, y, v, self._t + 1
        arrived = x >= ROAD_LENGTH
        out = abs(y) > 1.0 and not arrived
        r_eff = cfg.beta_d * progress + cfg.beta_s * v / V_MAX
        r_lane = -cfg.beta_c * min(abs(y), 1.0)
        r_term = cfg.success_reward if arrived else (-cfg.out_of_road_penalty if out else 0.0)
        terminated = bool(arrived or out)
        truncated = bool(self._t >= cfg.horizon) and not terminated
        info = {
            "r_eff": float(r_eff), "r_lane": float(r_lane), "r_term": float(r_term),
            "crash": False, "out_of_road": bool(out), "crash_vehicle": False, "crash_object": False,
            "arrive_dest": bool(arrived), "route_completion": float(min((x - self._start_m) / (ROAD_LENGTH - self._start_m), 1.0)),
            "distance": float(x - self._start_m), "start_m": self._start_m, "speed_kmh": 3.6 * v, "scenario": self.scenario,
            "map_seed": self.start_seed + self.scenario, "terminated": terminated, "truncated": truncated,
        }
        return self._obs(), float(r_eff + r_lane + r_term), terminated, truncated, info

    def scripted_action(self, speed_kmh: float) -> np.ndarray:
        """The scripted prefill policy (``train.prefill_policy=scripted``): throttle towards
        ``speed_kmh`` (capped at V_MAX) and steer so that the next y is 0 (the drift countered)."""
        target = min(speed_kmh / 3.6, V_MAX)
        throttle = float(np.clip((target - self._v) / ACCEL, -1.0, 1.0))
        v = float(np.clip(self._v + ACCEL * throttle, 0.0, V_MAX))
        steer = float(np.clip(-(self._y + self._drift * v / V_MAX) / STEER, -1.0, 1.0))
        return np.array([steer, throttle], dtype=np.float32)

    def render(self):
        return np.ascontiguousarray(self._obs()["image"][:3].transpose(1, 2, 0))

    def close(self):
        pass

    def describe(self) -> Dict[str, Any]:
        from dataclasses import asdict

        return {"scenario_set": self.scenario_set, "seeds": [self.start_seed, self.start_seed + self.num_scenarios - 1],
                **asdict(self.cfg), "map": "fake straight road"}
