"""The paper's Table 2 metrics on synthetic episode logs with known crashes and distances."""

import math

import pytest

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
