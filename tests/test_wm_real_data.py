"""The world model overfits one small fixed batch of REAL MetaDrive data (issue 3)."""

import numpy as np
import pytest
import torch

from dreamer_sac.envcheck import lane_follow_action
from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.replay import ReplayRow, SequenceReplay
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.model import WorldModel

pytestmark = [pytest.mark.simulator, pytest.mark.usefixtures("one_thread")]


def collect(env, replay, steps, rng):
    """Scripted lane following with noise; rows laid out as in dreamer_sac/data.py."""
    obs, _ = env.reset(options={"scenario": 0})
    first = True
    for _ in range(steps):
        action = np.clip(lane_follow_action(env) + rng.normal(0, 0.2, 2), -1, 1).astype(np.float32)
        nxt, _, term, trunc, info = env.step(action)
        replay.add(ReplayRow(obs["image"], obs["vector"], action, {k: info[k] for k in replay.reward_parts},
                             terminated=term, truncated=trunc, is_first=first))
        first = False
        if term or trunc:
            replay.add(ReplayRow.final(nxt, 2))
            obs, _ = env.reset()
            first = True
        else:
            obs = nxt


def test_world_model_overfits_real_metadrive_batch(driving_env):
    cfg = EnvConfig(image_size=32, horizon=60)
    env = driving_env(cfg)
    replay = SequenceReplay(400, cfg.image_shape, cfg.vector_dim, 2, seed=0)
    collect(env, replay, 150, np.random.default_rng(0))
    batch = replay.sample(4, 16)
    torch.manual_seed(0)
    wm = WorldModel(WorldModelConfig(cnn_depth=8, mlp_units=64, mlp_layers=1, deter=64, stoch=8, classes=8, hidden=64,
                                     reward_bins=63, decoder_proj="bottleneck", lr=1e-3), cfg.image_shape, 125, 2)
    losses = []
    for _ in range(150):
        _, metrics = wm.train_step(batch)
        losses.append(metrics)
    first, last = losses[0], losses[-1]
    assert last["total_loss"] < first["total_loss"] / 5.0, (first["total_loss"], last["total_loss"])
    assert last["image_loss"] < first["image_loss"] / 5.0
    assert last["r_eff_loss"] < 0.1 * max(first["r_eff_loss"], 1e-3) + 0.02
