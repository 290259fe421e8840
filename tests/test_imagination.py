"""Open-loop imagination (issue 14): the API rollout, the video, `dreamer-sac imagine`, the report."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import dreamer_sac
from dreamer_sac.cli import main as cli_main
from dreamer_sac.experiments.imagination import imagination_frames, imagine_episode, rollout, write_gif
from fake_runs import make_untrained_run

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def agent():
    torch.manual_seed(0)
    return dreamer_sac.build_agent(dreamer_sac.make_config("dreamer-sac", "debug", device="cpu"))


def _episode(agent, steps=9, seed=0):
    rng = np.random.default_rng(seed)
    wm = agent.world_model
    c, h, w = wm.image_shape
    return {"image": rng.integers(0, 256, (steps + 1, c, h, w), dtype=np.uint8),
            "vector": rng.normal(size=(steps + 1, wm.vector_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
            "reward": rng.normal(size=steps), "end": "time_out"}


def test_imagine_shapes_alignment_and_batching(agent):
    ep = _episode(agent)
    ctx = {"image": ep["image"][:4], "vector": ep["vector"][:4], "action": ep["action"][:3]}
    acts = ep["action"][3:8]  # H = 5
    out = dreamer_sac.imagine(agent, ctx, acts)
    c, h, w = agent.world_model.image_shape
    assert out.image.shape == (6, c, h, w) and out.image.dtype == np.uint8
    assert out.vector.shape == (6, agent.world_model.vector_dim) and out.context_image.shape == (4, c, h, w)
    for k in ("reward", "r_eff", "r_lane", "r_term", "cont"):
        assert getattr(out, k).shape == (5,)
    assert np.allclose(out.reward, out.r_eff + out.r_lane + out.r_term, atol=1e-5)
    assert ((out.cont >= 0) & (out.cont <= 1)).all()
    # index 0 is the filtered last context observation: its decode equals the context's last reconstruction
    assert np.array_equal(out.image[0], out.context_image[-1])
    # the same through the world model by hand: filter, then the shared open-loop rollout
    wm = agent.world_model
    with torch.no_grad():
        row_actions = torch.as_tensor(np.concatenate([ep["action"][:3], acts[:1]]))[None]
        is_first = torch.tensor([[1.0, 0, 0, 0]])
        post, _ = wm.observe(torch.as_tensor(ctx["image"])[None], torch.as_tensor(ctx["vector"])[None], row_actions,
                             is_first, sample=False)
        pred = rollout(wm, post[:, 3], torch.as_tensor(acts)[None])
        reward = wm.heads(wm.feature(pred)[:, :-1], torch.as_tensor(acts)[None])["reward"][0].numpy()
    assert np.allclose(out.reward, reward, atol=1e-5)
    batched = dreamer_sac.imagine(agent, {k: np.stack([v, v]) for k, v in ctx.items()}, np.stack([acts, acts]))
    assert batched.reward.shape == (2, 5) and np.allclose(batched.reward[1], out.reward, atol=1e-5)
    # the actions matter: other actions, other predictions
    assert not np.allclose(dreamer_sac.imagine(agent, ctx, -acts).cont, out.cont)  # reward heads start at 0
    with pytest.raises(ValueError, match="actions"):
        dreamer_sac.imagine(agent, {**ctx, "action": ctx["action"][:2]}, acts)  # 4 observations need 3 actions
    with pytest.raises(ValueError, match="actions must be"):
        dreamer_sac.imagine(agent, ctx, acts[:, :1])


def test_imagination_video_frames(agent, tmp_path):
    result = imagine_episode(agent, _episode(agent), context=3, horizon=20)
    assert result["horizon"] == 7  # clipped to what the episode holds: 9 steps - 3 + 1
    assert result["real_reward"].shape == (7,) and result["imagination"].reward.shape == (7,)
    frames = imagination_frames(result, "t")
    assert len(frames) == 3 + 7 and frames[0].ndim == 3 and frames[0].shape[2] == 3
    path = write_gif(frames, tmp_path / "imagine_test.gif")
    import imageio.v2 as imageio

    assert len(imageio.mimread(path)) == 10


def test_report_embeds_the_imagination_next_to_the_driving_gif(tmp_path):
    from dreamer_sac.experiments.report import write_report

    run = make_untrained_run(tmp_path / "demo" / "dreamer-sac")
    (run / "eval_test.gif").write_bytes(b"GIF89a")
    (run / "imagine_test.gif").write_bytes(b"GIF89a")
    (run / "imagine_test.json").write_text(json.dumps({"context": 5, "horizon": 30, "reward_mae": 0.25}))
    report, _ = write_report(tmp_path / "demo")
    text = report.read_text()
    assert "](dreamer-sac/imagine_test.gif)" in text and "](dreamer-sac/eval_test.gif)" in text
    assert "open-loop steps" in text and "0.250" in text


@pytest.mark.simulator
def test_imagine_command_on_the_real_task(tmp_path):
    run = make_untrained_run(tmp_path / "run")
    assert cli_main(["imagine", str(run), "--context", "3", "--horizon", "6"]) == 0
    meta = json.loads((run / "imagine_test.json").read_text())
    assert meta["horizon"] == 6 and len(meta["reward_real"]) == len(meta["reward_pred"]) == 6
    assert meta["map_seed"] == 1000 and (run / "imagine_test.gif").stat().st_size > 1000
