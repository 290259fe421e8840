"""Reward parts declared by the environment: an env (a fake-task subclass defined here, registered
from outside the package) declares a fourth part, and the replay columns, the batch, the world
model's heads and losses and the evaluation's per-part sums follow, trained through the CLI path.
The paper's three stay the default, with their old parameter and column names."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import dreamer_sac
from dreamer_sac.cli import main as cli_main
from dreamer_sac.data import DEFAULT_REWARD_PARTS, RewardPart
from dreamer_sac.envs import kinds
from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.envs.fake import FakeDrivingEnv
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.training.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint
from dreamer_sac.training.logger import read_metrics
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.model import WorldModel

KIND = "fake-steer-cost"


class SteeringCostEnv(FakeDrivingEnv):
    """The fake task plus a steering cost, a fourth reward part (the only thing a new term needs)."""

    reward_parts = DEFAULT_REWARD_PARTS + (RewardPart("r_steer", "mse"),)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        r_steer = -0.1 * abs(float(np.clip(np.asarray(action, dtype=np.float64).reshape(2)[0], -1.0, 1.0)))
        info["r_steer"] = r_steer
        return obs, reward + r_steer, terminated, truncated, info


@pytest.fixture
def steer_kind():
    kinds.register_env(KIND, SteeringCostEnv)
    yield KIND
    kinds.unregister_env(KIND)


def test_default_parts_keep_the_old_names():
    assert EnvConfig().reward_parts == DEFAULT_REWARD_PARTS == EnvConfig(kind="fake").reward_parts
    wm = WorldModel(WorldModelConfig(cnn_depth=2, mlp_units=8, mlp_layers=1, deter=8, stoch=2, classes=2, hidden=8,
                                     reward_bins=7), (3, 16, 16), 4, 2)
    keys = {k.split(".")[0] for k in wm.state_dict()}
    assert {"r_eff_head", "r_lane_head", "r_term_head"} <= keys
    assert wm.r_term_head.out.out_features == 7 and wm.r_eff_head.out.out_features == 1
    assert SequenceReplay(8, (3, 16, 16), 4, 2).columns[3:6] == ("r_eff", "r_lane", "r_term")


def test_bad_declarations_fail_with_one_message():
    with pytest.raises(ValueError, match="loss='l1'"):
        RewardPart("r_x", "l1")
    with pytest.raises(ValueError, match="is_last"):
        RewardPart("is_last")


@pytest.mark.parametrize("algo", ["dreamer-sac", "dreamerv3", "sac"])
def test_a_fourth_part_trains_through_the_cli(tmp_path, steer_kind, algo):
    out = tmp_path / "run"
    argv = ["train", "--algo", algo, "--preset", "debug", "--out", str(out), "--no-progress"]
    for s in [f"env.kind={steer_kind}", "env.horizon=16", "train.async_env=false", "train.threads=1",
              "train.precision=fp32", "train.tensorboard=false", "train.total_steps=40", "train.prefill=12",
              "train.log_every=8", "train.checkpoint_every=0", "train.final_eval_episodes=1"]:
        argv += ["--set", s]
    assert cli_main(argv) == 0
    # the replay carries the fourth column
    manifest = json.loads((out / "replay" / "manifest.json").read_text())
    assert list(manifest["columns"])[3:7] == ["r_eff", "r_lane", "r_term", "r_steer"]
    replay = SequenceReplay.from_dir(out / "replay")
    assert replay.reward_parts == ("r_eff", "r_lane", "r_term", "r_steer")
    batch = replay.sample(2, 4)
    assert batch.reward_parts == replay.reward_parts and (batch.r_steer <= 0).all()
    assert torch.allclose(batch.reward, batch.r_eff + batch.r_lane + batch.r_term + batch.r_steer)
    # the old three-part layout refuses this replay with one message naming both lists
    with pytest.raises(ValueError, match=r"reward parts \['r_eff', 'r_lane', 'r_term', 'r_steer'\] but this buffer"):
        SequenceReplay(64, replay.image_shape, replay.vector_dim, replay.action_dim).load(out / "replay")
    # the episodes sum it; the world model (if any) has a head for it and trains it
    records = read_metrics(out)
    assert any(r.get("train/episode/r_steer", 0.0) < 0 for r in records)
    run = dreamer_sac.load(out)
    assert json.loads((out / "train_summary.json").read_text())["final_eval"]["episodes"] == 1
    if not hasattr(run.agent, "world_model"):
        return
    assert any("train/wm/r_steer_loss" in r for r in records)
    wm = run.agent.world_model
    assert [p.name for p in wm.reward_parts] == ["r_eff", "r_lane", "r_term", "r_steer"]
    assert wm.r_steer_head.out.out_features == 1
    heads = wm.heads(torch.zeros(3, wm.feature_dim), torch.zeros(3, 2))
    assert torch.allclose(heads["reward"], heads["r_eff"] + heads["r_lane"] + heads["r_term"] + heads["r_steer"])
    # the checkpoint does not load into the three-part model: one message naming the extra head
    cfg = run.config
    cfg.env.kind = "fake"
    with pytest.raises(CheckpointError, match=r"unexpected key agent/world_model\.r_steer_head\."):
        load_checkpoint(latest_checkpoint(out / "checkpoints"), {"agent": dreamer_sac.build_agent(cfg, "cpu")}, None,
                        strict=False)
