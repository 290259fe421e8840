"""The Trainer is handed its parts (agent, replay, env factory, logger, cfg.train) and uses only
those: here each part is built by hand, one of them a stand-in, on the simulator-free task."""

from __future__ import annotations

import functools
import json

from dreamer_sac.agents import make_agent
from dreamer_sac.envs.workers import EnvFactory
from dreamer_sac.presets import resolve
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.training.logger import Logger, read_metrics
from dreamer_sac.training.loop import Trainer, build_trainer


def _cfg():
    return resolve("sac", "debug", ["env.kind=fake", "env.horizon=12", "train.async_env=false", "train.threads=1",
                                    "train.precision=fp32", "train.tensorboard=false", "train.total_steps=30",
                                    "train.prefill=10", "train.log_every=10", "train.final_eval_episodes=1",
                                    "train.checkpoint_every=0"])


def test_trainer_runs_on_parts_handed_in(tmp_path):
    cfg = _cfg()
    agent = make_agent(cfg, "cpu")
    replay = SequenceReplay(100, cfg.env.image_shape, cfg.env.vector_dim, cfg.env.action_dim, seed=3)
    asked = []

    def make_env(scenarios):
        asked.append(scenarios)
        return EnvFactory(cfg.env, scenarios)

    logger = Logger(tmp_path, use_tensorboard=False)
    trainer = Trainer(agent, replay, make_env, logger, cfg.train, run_dir=tmp_path, seed=3,
                      config={"algo": "sac", "preset": "debug"}, progress=False)
    try:
        result = trainer.run()
    finally:
        trainer.close()
    assert trainer.replay is replay and result["counters"]["step"] == 30
    assert replay.total_added >= 30 and asked == ["train", "test"]  # the env factory made both envs
    assert result["algo"] == "sac" and result["seed"] == 3 and result["final_eval"]["episodes"] == 1
    assert json.loads((tmp_path / "train_summary.json").read_text())["counters"]["step"] == 30
    assert [r["step"] for r in read_metrics(tmp_path) if "train/updates" in r] == [10, 20, 30]


def test_build_trainer_is_one_call_from_a_config(tmp_path):
    cfg = _cfg()
    trainer = build_trainer(cfg, make_agent(cfg, "cpu"), tmp_path, progress=False)
    try:
        assert trainer.tcfg is cfg.train and trainer.config == cfg.to_dict()
        assert trainer.replay.capacity == cfg.train.replay_rows
    finally:
        trainer.close()
