"""The simulator-free driving task (env.kind=fake): same contract as MetaDriveCCEnv, hand-checked dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.envs.fake import ACCEL, DT, ROAD_LENGTH, STEER, V_MAX, FakeDrivingEnv
from dreamer_sac.envs.workers import EnvFactory

# the info keys MetaDriveCCEnv.step returns (dreamer_sac/envs/driving.py)
STEP_INFO_KEYS = {"r_eff", "r_lane", "r_term", "crash", "out_of_road", "crash_vehicle", "crash_object", "arrive_dest",
                  "route_completion", "distance", "start_m", "speed_kmh", "scenario", "map_seed", "terminated", "truncated"}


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


# ----------------------------------------------------------------------------- random starts (env.random_start)
def test_scenario_set_start_draws_only_when_asked():
    from dreamer_sac.envs.config import ScenarioSet

    train, test = ScenarioSet.named("train"), ScenarioSet.named("test")
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert train.start(rng, 0.0) is None and test.start(rng, 1.0) is None
    assert rng.bit_generator.state == state, "no random start configured: the reset stream must not change"
    assert test.start(rng, 0.0, {"start": 0.25}) == 0.25  # forced on any set
    with pytest.raises(ValueError, match="start=1.5"):
        train.start(rng, 0.0, {"start": 1.5})
    draws = [train.start(rng, 0.3) for _ in range(4000)]
    started = [u for u in draws if u is not None]
    assert len(started) / len(draws) == pytest.approx(0.3, abs=0.03)
    assert 0.0 <= min(started) and max(started) < 1.0 and np.mean(started) == pytest.approx(0.5, abs=0.03)


def test_fake_random_start_moves_the_car_along_the_road_and_keeps_the_destination():
    env = FakeDrivingEnv(EnvConfig(kind="fake", image_size=32, random_start=1.0), "train")
    _, info = env.reset(seed=1)
    start = info["start_m"]
    assert 0.0 <= start <= ROAD_LENGTH - 10.0 and env._x == start
    assert info["route_length"] == pytest.approx(ROAD_LENGTH - start)
    _, _, _, _, step = env.step(np.array([0.0, 1.0], np.float32))
    assert step["start_m"] == start and step["distance"] == pytest.approx(ACCEL * DT)  # metres since the start
    assert step["route_completion"] == pytest.approx(ACCEL * DT / (ROAD_LENGTH - start))
    # forced halfway: arrives after the remaining 25 m; the same seed gives the same start
    _, info = env.reset(options={"start": 0.5, "scenario": 0})
    assert info["start_m"] == pytest.approx(0.5 * (ROAD_LENGTH - 10.0))
    assert env.reset(seed=4)[1]["start_m"] == env.reset(seed=4)[1]["start_m"]
    # validation and test always start at the beginning
    for name in ("val", "test"):
        other = FakeDrivingEnv(EnvConfig(kind="fake", image_size=32, random_start=1.0), name)
        assert all(other.reset(seed=s)[1]["start_m"] == 0.0 for s in range(5))
