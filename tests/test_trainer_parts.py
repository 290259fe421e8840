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


def test_scripted_prefill_acts_with_the_envs_scripted_action_plus_noise(tmp_path):
    """train.prefill_policy=scripted: every prefill action is the env's scripted_action at this
    episode's target speed (drawn per episode from [0.5, 1.5] x prefill_speed_kmh) plus N(0, 0.1)
    noise, clipped; reconstructed here from the same generator the trainer seeds (seed + 1)."""
    import numpy as np

    from dreamer_sac.envs.fake import FakeDrivingEnv
    from dreamer_sac.training.loop import SCRIPTED_PREFILL_NOISE

    cfg = resolve("sac", "debug", ["env.kind=fake", "env.horizon=12", "train.async_env=false", "train.threads=1",
                                   "train.precision=fp32", "train.tensorboard=false", "train.total_steps=20",
                                   "train.prefill=20", "train.log_every=0", "train.final_eval_episodes=0",
                                   "train.eval_every=0", "train.checkpoint_every=0", "train.prefill_policy=scripted",
                                   "train.prefill_speed_kmh=30", "seed=5"])
    trainer = build_trainer(cfg, make_agent(cfg, "cpu"), tmp_path, progress=False)
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = trainer.replay.gather(np.array([trainer.replay.oldest]), trainer.replay.total_added, "cpu")
    actions, is_last = rows.action[0].numpy(), rows.is_last[0].numpy()
    rng = np.random.default_rng(5 + 1)
    env = FakeDrivingEnv(cfg.env, "train")
    env.reset(seed=5)
    speed, expected, speeds = 30.0 * rng.uniform(0.5, 1.5), [], []
    speeds.append(speed)
    for t in range(len(actions)):
        if is_last[t]:  # final-observation row: the next episode starts with a new target speed
            env.reset()
            speed = 30.0 * rng.uniform(0.5, 1.5)
            speeds.append(speed)
            expected.append(np.zeros(2, np.float32))
            continue
        a = np.clip(env.scripted_action(speed) + rng.normal(0.0, SCRIPTED_PREFILL_NOISE, 2), -1, 1).astype(np.float32)
        expected.append(a)
        env.step(a)
    np.testing.assert_allclose(actions, np.stack(expected), atol=1e-6)
    assert len(speeds) >= 2 and all(15.0 <= s <= 45.0 for s in speeds)  # several episodes, each its own speed


def test_scripted_prefill_needs_an_env_with_a_scripted_action(tmp_path):
    import pytest

    from dreamer_sac.config import ConfigError
    from dreamer_sac.envs.fake import FakeDrivingEnv
    from dreamer_sac.envs.kinds import register_env

    class NoScript(FakeDrivingEnv):
        scripted_action = None

    register_env("fake-noscript", NoScript, replace=True)
    cfg = resolve("sac", "debug", ["env.kind=fake-noscript", "train.async_env=false", "train.threads=1",
                                   "train.tensorboard=false", "train.prefill_policy=scripted"])
    trainer = build_trainer(cfg, make_agent(cfg, "cpu"), tmp_path, progress=False)
    try:
        with pytest.raises(ConfigError, match="prefill_policy='scripted'.*scripted_action"):
            trainer.run()
    finally:
        trainer.close()


def _order_of_step_and_update(tmp_path, overlap: bool):
    """The order in which one trainer steps the simulator and updates, with an in-process env
    standing in for the worker (async_env=true with overlap_env=``overlap``)."""
    from dreamer_sac.envs.workers import LocalEnv

    cfg = resolve("sac", "debug", ["env.kind=fake", "env.horizon=12", "train.threads=1", "train.precision=fp32",
                                   "train.tensorboard=false", "train.total_steps=14", "train.prefill=10",
                                   "train.final_eval_episodes=0", "train.checkpoint_every=0",
                                   f"train.overlap_env={str(overlap).lower()}"])
    events = []

    class SpyEnv(LocalEnv):  # the worker's API; records what the trainer asks of it
        def step_async(self, action):
            events.append("step_async")
            super().step_async(action)

        def step_wait(self):
            events.append("step_wait")
            return super().step_wait()

    trainer = build_trainer(cfg, make_agent(cfg, "cpu"), tmp_path, progress=False)
    trainer._make_train_env = lambda: SpyEnv(trainer.make_env("train"))
    learn = trainer._learn

    def spy_learn(step, acc):
        events.append("update" if step >= trainer.prefill else "no-update")
        return learn(step, acc)

    trainer._learn = spy_learn
    try:
        trainer.run()
    finally:
        trainer.close()
    return events[-3:], trainer.tcfg


def test_overlap_env_decides_whether_the_update_runs_while_the_simulator_steps(tmp_path):
    """overlap_env=true: step_async, update, step_wait (the simulator steps during the update; torch
    leaves it a core). overlap_env=false: step_async, step_wait, update (the update gets all cores)."""
    order, tcfg = _order_of_step_and_update(tmp_path / "overlap", True)
    assert order == ["step_async", "update", "step_wait"] and tcfg.overlaps_env
    order, tcfg = _order_of_step_and_update(tmp_path / "serial", False)
    assert order == ["step_async", "step_wait", "update"] and not tcfg.overlaps_env


def test_auto_threads_leave_the_simulator_a_core_only_when_it_overlaps(monkeypatch):
    import os

    from dreamer_sac.training.config import TrainConfig

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert TrainConfig(async_env=True, overlap_env=True).resolved_threads == 1
    assert TrainConfig(async_env=True, overlap_env=False).resolved_threads == 2
    assert TrainConfig(async_env=False, overlap_env=True).resolved_threads == 2
    assert TrainConfig(async_env=True, overlap_env=True, threads=3).resolved_threads == 3
    cpu = resolve("dreamer-sac", "cpu").train
    assert cpu.async_env and not cpu.overlap_env and not cpu.overlaps_env  # worker kept, no overlap
    assert resolve("dreamer-sac", "paper").train.overlaps_env
    from dreamer_sac.presets import config_from_dict

    old = resolve("dreamer-sac", "cpu").to_dict()
    del old["train"]["overlap_env"]  # a run saved before the field existed overlapped
    assert config_from_dict(old).train.overlaps_env
