"""Model-bias analysis (paper Sec. 4.5) on a tiny random world model and a hand-made replay."""

import argparse
import json

import numpy as np
import pytest
import torch

from dreamer_sac.experiments import bias
from dreamer_sac.experiments.bias import analyze_model_bias
from dreamer_sac.presets import resolve
from dreamer_sac.replay import ReplayRow, SequenceReplay
from dreamer_sac.world_model.model import WorldModel

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def cfg():
    return resolve("dreamer-sac", "debug")


@pytest.fixture(scope="module")
def world_model(cfg):
    torch.manual_seed(0)
    return WorldModel(cfg.world_model, cfg.env.image_shape, cfg.env.vector_dim, cfg.env.action_dim)


def fill(replay, lengths, seed=0):
    """Episodes of the given numbers of actions (L + 1 rows each, the last one is_last); the reward
    of row t of episode e is r_eff = e + t / 100 (r_lane = r_term = 0), so a row names itself."""
    rng = np.random.default_rng(seed)
    c, h, w = replay.image_shape
    for e, length in enumerate(lengths):
        for t in range(length + 1):
            last = t == length
            image = rng.integers(0, 256, (c, h, w), dtype=np.uint8)
            vector = rng.normal(size=replay.vector_dim).astype(np.float32)
            if last:
                replay.add(ReplayRow.final({"image": image, "vector": vector}, replay.action_dim))
                continue
            action = rng.uniform(-1, 1, replay.action_dim).astype(np.float32)
            replay.add(ReplayRow(image, vector, action, {"r_eff": e + t / 100.0, "r_lane": 0.0, "r_term": 0.0},
                                 terminated=t == length - 1 and e % 2 == 0, is_first=t == 0))
    return replay


def make_replay(cfg, lengths, seed=0):
    rows = sum(lengths) + len(lengths)
    return fill(SequenceReplay(rows, cfg.env.image_shape, cfg.env.vector_dim, cfg.env.action_dim, seed=seed), lengths, seed)


def test_depth_indexed_arrays_and_exact_cosine_at_depth_zero(cfg, world_model):
    replay = make_replay(cfg, [12, 9, 15])
    H = 3
    out = analyze_model_bias(world_model, replay, num_trajectories=16, horizon=H, seed=0, context=2, batch_size=5)
    assert out["depth"] == [0, 1, 2, 3]
    for key in ("cosine_deter", "cosine_feature", "reward_mae", "reward_real_mean", "reward_pred_mean",
                "cosine_deter_std", "reward_real", "reward_pred"):
        assert len(out[key]) == H + 1, key
    assert out["cosine_deter"][0] == 1.0 and out["cosine_feature"][0] == 1.0  # exactly: the start state itself
    assert out["cosine_deter_std"][0] == 0.0
    # h_1 = f(h_0, z_0, a_0) is shared by posterior and prior: the hidden state agrees at depth 1 too
    assert out["cosine_deter"][1] == pytest.approx(1.0, abs=1e-6)
    assert all(-1.0 <= v <= 1.0 + 1e-12 for v in out["cosine_feature"])
    assert out["cosine_feature"][H] < 1.0  # a random model's prior drifts away from the posterior
    # windows of context + H = 5 rows inside one episode: 12-4 + 9-4 + 15-4 = 24 exist, 16 requested
    assert out["num_trajectories"] == 16 and all(len(v) == 16 for v in out["reward_real"])
    real, pred = np.array(out["reward_real"]), np.array(out["reward_pred"])
    np.testing.assert_allclose(out["reward_mae"], np.abs(pred - real).mean(1), atol=1e-5)
    # real rewards at consecutive depths are consecutive rows of one episode (r = e + t/100)
    np.testing.assert_allclose(np.diff(real, axis=0), 0.01, atol=1e-5)
    # same seed, same windows and numbers; the replay's own sampler is untouched
    state = replay.rng_state()
    again = analyze_model_bias(world_model, replay, num_trajectories=16, horizon=H, seed=0, context=2, batch_size=7)
    assert again["reward_real"] == out["reward_real"] and replay.rng_state() == state


def test_windows_never_cross_an_episode_boundary(cfg, world_model):
    # one episode of exactly context + H actions holds exactly one valid window; short ones hold none
    replay = make_replay(cfg, [3, 6, 2])
    out = analyze_model_bias(world_model, replay, num_trajectories=50, horizon=4, context=2)
    assert out["num_trajectories"] == 1
    # that window starts at row 0 of episode 1; the start row is context - 1 = 1
    assert [r[0] for r in out["reward_real"]] == pytest.approx([1.01, 1.02, 1.03, 1.04, 1.05])
    with pytest.raises(ValueError, match="no window"):
        analyze_model_bias(world_model, make_replay(cfg, [3, 4, 2]), num_trajectories=8, horizon=4, context=2)


def test_agent_with_world_model_is_accepted_and_model_free_is_refused(cfg, world_model):
    replay = make_replay(cfg, [10])

    class Holder:
        pass

    agent = Holder()
    agent.world_model = world_model
    assert analyze_model_bias(agent, replay, num_trajectories=2, horizon=2, context=1)["depth"] == [0, 1, 2]
    with pytest.raises(TypeError, match="no world model"):
        analyze_model_bias(torch.nn.Linear(2, 2), replay, horizon=2)


def test_bias_experiment_loads_a_run_and_writes_json_and_figures(tmp_path, cfg):
    """`dreamer-sac experiment bias --run RUN --out DIR` on a run directory made without the simulator."""
    from dreamer_sac.agents import make_agent
    from dreamer_sac.training.checkpoint import save_checkpoint
    from dreamer_sac.utils.atomic import atomic_write_json

    run = tmp_path / "grid" / "A3" / "seed0"
    agent = make_agent(cfg, torch.device("cpu"))
    atomic_write_json(run / "config.json", cfg.to_dict())
    save_checkpoint(run / "checkpoints", 60, {"agent": agent}, agent.optimizers(), agent.extra_state(),
                    {"config": cfg.to_dict()})
    make_replay(cfg, [14, 11]).save(run / "replay")
    out = tmp_path / "grid"
    args = argparse.Namespace(name="bias", out=str(out), run=None, set=["trajectories=8", "horizon=3"], preset="debug")
    assert bias.main(args) == 0  # finds A3/seed0 under --out by itself
    result = json.loads((out / "bias.json").read_text())
    assert result["horizon"] == 3 and result["num_trajectories"] == 8 and result["cosine_deter"][0] == 1.0
    assert result["tests"]["depths"] == [1, 3] and result["tests"]["cosine_deter_change"]["n"] == 8
    assert result["histogram_windows"] == 8 and len(result["reward_real"][3]) == 8
    assert result["step"] == 60 and result["algo"] == "dreamer-sac" and result["run"] == str(run)
    assert (out / "figures" / "bias_curves.png").stat().st_size > 0
    assert (out / "figures" / "bias_hist.png").stat().st_size > 0
    with pytest.raises(bias.ConfigError, match="takes"):
        bias.main(argparse.Namespace(out=str(out), run=str(run), set=["horizn=3"]))


def test_next_state_heads_score_depth_k_at_the_predicted_state_k_plus_1(cfg, monkeypatch):
    """With world_model.head_input='next_state' the reward of row s+k is read at the predicted
    state of row s+k+1: the rollout goes one step further and the windows are one row longer."""
    import dataclasses

    torch.manual_seed(0)
    wm = WorldModel(dataclasses.replace(cfg.world_model, head_input="next_state"), cfg.env.image_shape,
                    cfg.env.vector_dim, cfg.env.action_dim)
    seen = []
    original = wm.reward

    def spy(feature, action, next_feature=None):
        seen.append((feature.clone(), next_feature.clone()))
        return original(feature, action, next_feature)

    monkeypatch.setattr(wm, "reward", spy)
    H = 3
    out = analyze_model_bias(wm, make_replay(cfg, [12, 9, 15]), num_trajectories=8, horizon=H, context=2, batch_size=8)
    assert out["depth"] == [0, 1, 2, 3] and len(out["reward_pred"]) == H + 1
    feature, nxt = seen[0]
    assert feature.shape[1] == nxt.shape[1] == H + 1
    torch.testing.assert_close(nxt[:, :-1], feature[:, 1:])  # next_feature = the state one row later
    # windows of context + H + 1 = 6 rows inside one episode: 12-5 + 9-5 + 15-5 = 21 (>= 8 requested)
    assert out["num_trajectories"] == 8


def test_bias_tests_are_hand_computed_per_window_differences():
    """Claim 6's numbers (plan.md): per-window differences between the last depth and depth 1,
    the rare-negative share difference at the last depth, and the real-negative rows' error."""
    cos = np.array([[1.0, 0.9, 0.5], [1.0, 0.8, 0.6]])  # depth 2 - depth 1: -0.4, -0.2
    err = np.array([[0.0, 1.0, 3.0], [0.0, 2.0, 2.0]])  # +2, 0
    real = np.array([[0.5, 0.5, -40.0], [0.5, 0.2, 0.1]])  # one real terminal, at the last depth
    pred = np.array([[0.4, 0.6, -30.0], [0.3, -12.0, -20.0]])  # predicted rare: window 0 and 1 at depth 2
    t = bias.bias_tests(cos, cos * 2, err, real, pred)
    assert t["depths"] == [1, 2] and t["rare_threshold"] == -10.0
    assert t["cosine_deter_change"]["mean"] == pytest.approx(-0.3) and t["cosine_deter_change"]["n"] == 2
    assert t["cosine_deter_change"]["low"] == pytest.approx(-0.4) and t["cosine_deter_change"]["high"] == pytest.approx(-0.2)
    assert t["cosine_feature_change"]["mean"] == pytest.approx(-0.6)
    assert t["reward_mae_change"]["mean"] == pytest.approx(1.0)
    # depth 2: predicted rare in both windows, real in window 0 only -> per window (0, 1)
    assert t["rare_negative_pred_share"] == 1.0 and t["rare_negative_real_share"] == 0.5
    assert t["rare_negative_share_diff"]["mean"] == pytest.approx(0.5)
    assert t["rare_negative_share_diff"]["low"] == 0.0 and t["rare_negative_share_diff"]["high"] == 1.0
    # the one real row below -10 (window 0, depth 2): predicted -30 against -40
    assert t["rare_negative_real_rows"] == 1
    assert t["rare_negative_pred_minus_real"] == {"mean": 10.0, "low": 10.0, "high": 10.0, "n": 1}
    none = bias.bias_tests(cos, cos, err, real * 0, pred * 0)  # no rare row at all: null, not an error
    assert none["rare_negative_pred_minus_real"]["mean"] is None and none["rare_negative_real_rows"] == 0
    with pytest.raises(ValueError, match="horizon of at least 1"):
        bias.bias_tests(cos[:, :1], cos[:, :1], err[:, :1], real[:, :1], pred[:, :1])
