"""The paper's Table 2 metrics on synthetic episode logs with known crashes and distances."""

import math

import torch

import pytest

from dreamer_sac.config import ConfigError
from dreamer_sac.training.evaluation import EpisodeStats, markdown_table, summarize_episodes, topdown_to_rgb


def _episode(steps, distance, crash=False, out=False, arrive=False, reward=1.0):
    stats = EpisodeStats()
    for i in range(steps):
        last = i == steps - 1
        stats.add(reward, {"r_eff": reward, "r_lane": 0.0, "r_term": 0.0, "distance": distance * (i + 1) / steps,
                           "crash": crash and last, "out_of_road": out and last, "arrive_dest": arrive and last,
                           "route_completion": 0.5, "scenario": 3})
    return stats.summary()


def test_table2_metrics_hand_computed():
    # 4 episodes: 500 m + crash, 250 m + off-road, 1000 m arrival, 250 m crash -> D_total = 2 km
    eps = [_episode(100, 500, crash=True), _episode(50, 250, out=True), _episode(250, 1000, arrive=True),
           _episode(100, 250, crash=True)]
    s = summarize_episodes(eps)
    assert s["episodes"] == 4
    assert s["collision_per_km"] == pytest.approx(2 / 2.0)  # N_collision / D_total
    assert s["out_of_road_per_km"] == pytest.approx(1 / 2.0)
    assert s["success_rate"] == pytest.approx(0.25)
    assert s["avg_distance_m"] == pytest.approx(500.0)
    assert s["max_distance_m"] == pytest.approx(1000.0)
    # 2 km in (100+50+250+100) * 0.4 s = 200 s -> 36 km/h
    assert s["avg_speed_kmh"] == pytest.approx(36.0)
    assert s["return_mean"] == pytest.approx((100 + 50 + 250 + 100) / 4)
    assert "| Collision (/km) | 1.00 |" in markdown_table(s, "t")


def test_an_arrival_past_the_lane_end_is_no_out_of_road_event():
    """MetaDrive's arrival band reaches 5 m past the final lane's end, where its out-of-road test is
    true too (3 of the 37 arrivals of a 60-minute checkpoint's 50 test episodes): the episode counts as an arrival only, as
    in R_term (Eq. 5) and end_state; a collision on the arrival step still counts."""
    arrived_off = _episode(100, 500, out=True, arrive=True)
    assert arrived_off["success"] == 1.0 and arrived_off["out_of_road"] == 0.0
    assert _episode(100, 500, crash=True, arrive=True)["crash"] == 1.0
    s = summarize_episodes([arrived_off, _episode(100, 500, out=True)])  # 1 km, one real out-of-road
    assert s["out_of_road_rate"] == 0.5 and s["out_of_road_per_km"] == pytest.approx(1.0)


def test_single_episode_summary_fields():
    e = _episode(10, 40.0, crash=True, reward=2.0)
    assert e["return"] == 20.0 and e["length"] == 10 and e["crash"] == 1.0 and e["success"] == 0.0
    assert e["distance_m"] == 40.0 and e["avg_speed_kmh"] == pytest.approx(3.6 * 40.0 / 4.0)


def test_a_policy_that_never_moves_has_undefined_rates_not_a_crash():
    s = summarize_episodes([_episode(300, 0.0)])
    assert math.isnan(s["collision_per_km"]) and math.isnan(s["avg_speed_kmh"]) is False
    assert s["avg_speed_kmh"] == 0.0
    with pytest.raises(ValueError):
        summarize_episodes([])


def test_video_frame_from_topdown_channels():
    import numpy as np

    img = np.zeros((5, 20, 20), np.uint8)
    img[0, :, 5:15] = 200
    frame = topdown_to_rgb(img)
    assert frame.shape == (20, 20, 3) and frame.dtype == np.uint8
    assert frame[0, 10, 0] > 0 and frame[0, 0, 0] == 0
    assert tuple(frame[10, 10]) == (40, 230, 40)  # the ego marker


def test_evaluate_policy_asks_the_agent_for_the_deterministic_or_the_exploring_policy():
    """``explore`` reaches every ``agent.act`` call (False by default: the reported evaluation)."""
    import numpy as np

    from dreamer_sac.training.evaluation import evaluate_policy

    class Env:
        action_space = type("Space", (), {"shape": (2,)})()

        obs = {"image": np.zeros((1, 4, 4), np.uint8), "vector": np.zeros(3, np.float32)}

        def reset(self, options=None):
            self.t = 0
            return self.obs, {}

        def step(self, action):
            self.t += 1
            info = {"r_eff": 1.0, "r_lane": 0.0, "r_term": 0.0, "distance": float(self.t), "truncated": self.t == 3}
            return self.obs, 1.0, False, self.t == 3, info

    class Agent:
        def __init__(self):
            self.calls = []

        def initial_state(self, n):
            return None

        def act(self, obs, prev, first, state, explore):
            self.calls.append(explore)
            return np.zeros((1, 2), np.float32), state

    for explore in (False, True):
        agent = Agent()
        eps = evaluate_policy(agent, Env(), 2, 2, explore=explore)
        assert len(eps) == 2 and agent.calls == [explore] * 6  # 2 episodes x 3 steps
    agent = Agent()
    evaluate_policy(agent, Env(), 1, 1)
    assert agent.calls == [False] * 3


def test_the_eval_record_names_the_road_driven_in_one_place():
    """``--map CCC`` drives CCC: the record's ``map`` and ``env.map`` agree (and on the long set
    both name the long road), so no reader can take the training road for the one driven."""
    from dreamer_sac.envs.config import EnvConfig
    from dreamer_sac.training.evaluation import make_eval_task

    env = EnvConfig()
    task = make_eval_task(env, "test", map="CCC").describe()
    assert task["map"] == task["env"]["map"] == "CCC"
    plain = make_eval_task(env, "test").describe()
    assert plain["map"] == plain["env"]["map"] == env.map
    long = make_eval_task(env, "long").describe()
    assert long["map"] == long["env"]["map"] == env.long_map != env.map


def _trained_looking_agent():
    """A debug Dreamer-SAC agent with random weights: deterministic, with a recurrent state."""
    import dreamer_sac

    cfg = dreamer_sac.make_config("dreamer-sac", "debug", ["env.kind=fake", "env.horizon=25"], device="cpu")
    torch.manual_seed(3)
    return cfg, dreamer_sac.build_agent(cfg)


def test_several_workers_drive_exactly_the_episodes_one_worker_drives():
    """Episodes handed to the next free env, the policy acting for each at batch 1: per-episode
    results (and their order) are bitwise those of one env; uneven episode lengths included."""
    from dreamer_sac.envs.fake import FakeDrivingEnv
    from dreamer_sac.envs.workers import LocalEnv
    from dreamer_sac.training.evaluation import evaluate_policy

    cfg, agent = _trained_looking_agent()
    make = lambda: FakeDrivingEnv(cfg.env, "test")  # noqa: E731
    one = evaluate_policy(agent, LocalEnv(make), 7, 50, scenario_offset=3)
    three = evaluate_policy(agent, [LocalEnv(make) for _ in range(3)], 7, 50, scenario_offset=3)
    assert one == three
    assert [e["scenario"] for e in one] == [float(i) for i in range(3, 10)]
    assert len({e["length"] for e in one}) > 1, "the check needs episodes of different lengths"
    # more envs than episodes: the extra ones stay idle
    assert evaluate_policy(agent, [LocalEnv(make) for _ in range(4)], 2, 50) == evaluate_policy(agent, LocalEnv(make), 2, 50)


def test_evaluate_starts_no_more_workers_than_episodes_and_records_them():
    from dreamer_sac.training.evaluation import evaluate, make_eval_task

    cfg, agent = _trained_looking_agent()
    task = make_eval_task(cfg.env, "test")
    res = evaluate(agent, task, 3, workers=2)
    assert res["workers"] == 2 and len(res["episodes"]) == 3
    assert evaluate(agent, task, 1, workers=2)["workers"] == 1
    assert res["episodes"] == evaluate(agent, task, 3, workers=1)["episodes"]
    with pytest.raises(ConfigError, match="--workers 0"):
        evaluate(agent, task, 3, workers=0)


@pytest.mark.simulator
def test_two_metadrive_workers_give_one_workers_episodes():
    """On MetaDrive too: a reset with a scenario index is the same episode in any worker, whatever it
    drove before, so two workers side by side reproduce one worker's evaluation exactly."""
    import dreamer_sac
    from dreamer_sac.training.evaluation import evaluate, make_eval_task

    cfg = dreamer_sac.make_config("dreamer-sac", "debug", ["env.horizon=30"], device="cpu")
    torch.manual_seed(4)
    agent = dreamer_sac.build_agent(cfg)
    task = make_eval_task(cfg.env, "val")
    one = evaluate(agent, task, 4, workers=1)
    two = evaluate(agent, task, 4, workers=2)
    assert two["workers"] == 2 and one["episodes"] == two["episodes"]


@pytest.mark.parametrize("algo", ["dreamer-sac", "sac"])
def test_acting_at_batch_one_gives_the_same_bits_on_one_and_two_threads(algo):
    """evaluate_policy acts on one thread when several simulators run; that keeps the run's results
    only because a batch-1 action does not depend on the thread count (at the cpu preset's sizes)."""
    import numpy as np

    import dreamer_sac

    cfg = dreamer_sac.make_config(algo, "cpu", [], device="cpu")
    torch.manual_seed(0)
    agent = dreamer_sac.build_agent(cfg)
    threads = torch.get_num_threads()
    actions = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            rng = np.random.default_rng(0)
            state, prev, out = agent.initial_state(1), np.zeros((1, 2), np.float32), []
            for t in range(12):
                obs = {"image": rng.integers(0, 255, (1,) + cfg.env.image_shape, dtype=np.uint8),
                       "vector": rng.standard_normal((1, cfg.env.vector_dim)).astype(np.float32)}
                action, state = agent.act(obs, prev, np.array([t == 0]), state, explore=False)
                prev = action.astype(np.float32)
                out.append(action)
            actions[n] = np.concatenate(out)
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(actions[1], actions[2])
