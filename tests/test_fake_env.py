"""The simulator-free driving task (env.kind=fake): same contract as MetaDriveCCEnv, hand-checked dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.envs.fake import ACCEL, DT, ROAD_LENGTH, STEER, V_MAX, FakeDrivingEnv
from dreamer_sac.envs.workers import EnvFactory

# the info keys MetaDriveCCEnv.step returns (dreamer_sac/envs/driving.py)
STEP_INFO_KEYS = {"r_eff", "r_lane", "r_term", "crash", "out_of_road", "crash_vehicle", "crash_object", "arrive_dest",
                  "route_completion", "distance", "speed_kmh", "scenario", "map_seed", "terminated", "truncated"}


def make(**kw) -> FakeDrivingEnv:
    return FakeDrivingEnv(EnvConfig(kind="fake", image_size=32, **kw), "test")


def test_spaces_observation_and_info_contract():
    env = make()
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert obs["image"].shape == EnvConfig(image_size=32).image_shape and obs["image"].dtype == np.uint8
    assert obs["vector"].shape == (EnvConfig().vector_dim,) and obs["vector"].dtype == np.float32
    assert info["map_seed"] == 1000 + info["scenario"]
    obs, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0], np.float32))
    assert set(info) == STEP_INFO_KEYS
    assert reward == pytest.approx(info["r_eff"] + info["r_lane"] + info["r_term"])


def test_dynamics_hand_computed_first_step():
    env = make()
    env.reset(options={"scenario": 0})
    d = env._drift
    _, _, _, _, info = env.step(np.array([0.5, 1.0]))
    v = ACCEL  # from rest at full throttle
    y = STEER * 0.5 + d * v / V_MAX
    cfg = env.cfg
    assert info["speed_kmh"] == pytest.approx(3.6 * v)
    assert info["distance"] == pytest.approx(v * DT)
    assert info["r_eff"] == pytest.approx(cfg.beta_d * v * DT + cfg.beta_s * v / V_MAX)
    assert info["r_lane"] == pytest.approx(-cfg.beta_c * abs(y))
    assert info["r_term"] == 0.0


def test_arrival_out_of_road_and_truncation():
    env = make(horizon=100)
    env.reset(options={"scenario": 0})
    steps = 0
    while True:  # counter-steer the drift at full throttle: arrives
        v = min(env._v + ACCEL, V_MAX)
        steer = np.clip(-(env._drift * v / V_MAX + env._y) / STEER, -1, 1)
        _, _, term, trunc, info = env.step(np.array([steer, 1.0]))
        steps += 1
        if term or trunc:
            break
    assert term and info["arrive_dest"] and info["r_term"] == env.cfg.success_reward
    # speeds 2.5, 5, 7.5, 10, 10, ... m/s -> 1, 2, 3, 4, 4, ... m per decision: 50 m after 4 + 10 decisions
    assert ROAD_LENGTH == 50.0 and steps == 14
    env.reset(options={"scenario": 1})
    for _ in range(10):  # full steering: off the road, terminated with the penalty
        _, _, term, trunc, info = env.step(np.array([1.0, 0.0]))
        if term:
            break
    assert term and info["out_of_road"] and info["r_term"] == -env.cfg.out_of_road_penalty and not trunc
    env = make(horizon=5)
    env.reset(options={"scenario": 2})
    for t in range(5):
        _, _, term, trunc, _ = env.step(np.zeros(2))
    assert trunc and not term  # standing still: a time limit, not a termination


def test_deterministic_per_seed_and_scenarios_differ():
    a, b = make(), make()
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    acts = np.random.default_rng(0).uniform(-1, 1, (8, 2))
    for act in acts:
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra[0]["image"], rb[0]["image"]) and ra[1] == rb[1]
    drifts = {FakeDrivingEnv(EnvConfig(kind="fake"), "test")._drift_of(s) for s in range(1000, 1050)}
    assert len(drifts) == 50
    with pytest.raises(ValueError, match="outside"):
        a.reset(options={"scenario": 50})


def test_factory_builds_the_fake_env_and_config_validates_kind():
    env = EnvFactory(EnvConfig(kind="fake", image_size=32), "train")()
    assert isinstance(env, FakeDrivingEnv) and env.num_scenarios == 10
    from dreamer_sac.config import ConfigError

    with pytest.raises(ConfigError, match="env.kind"):
        EnvConfig(kind="carla").validate()


def test_random_policy_is_far_below_an_oracle():
    """The task separates learning from chance (what the learning regression test relies on)."""
    env = make(horizon=40)
    rng = np.random.default_rng(0)

    def mean_return(policy):
        total = 0.0
        for i in range(20):
            env.reset(options={"scenario": i})
            while True:
                _, r, term, trunc, _ = env.step(policy())
                total += r
                if term or trunc:
                    break
        return total / 20

    def oracle():
        v = min(env._v + ACCEL, V_MAX)
        return np.array([np.clip(-(env._drift * v / V_MAX + env._y) / STEER, -1, 1), 1.0])

    assert mean_return(lambda: rng.uniform(-1, 1, 2)) < 10.0 < 50.0 < mean_return(oracle)
