"""Learning regression test (issue 12): Dreamer-SAC must clearly beat a random policy on the
simulator-free driving task (``env.kind=fake``) after a fixed number of updates with a fixed seed.

It trains through the real code path (``dreamer_sac.train`` -> Trainer -> replay -> world model ->
imagination -> SAC -> evaluation worker) with SAC fed *imagined rows only*
(``dreamer_sac.use_real=false``), so the critic can learn the task only through the world model's
rollouts and the Eq. 19 targets: a broken target, a wrong sign, or imagination that does not reach
the critic leaves the policy at chance. It is able to fail -- run it with one of::

    DREAMER_SAC_LEARNING_BREAK=eq19_sign    # imagined rewards enter Eq. 19 with the wrong sign
    DREAMER_SAC_LEARNING_BREAK=no_bootstrap # Eq. 19 targets without rewards (only gamma^N V)

and it fails (see docs/testing.md for the measured returns). ~1 minute on 2 CPU cores.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import dreamer_sac
from dreamer_sac.agents import dreamer_sac as ds
from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.envs.fake import FakeDrivingEnv

pytestmark = pytest.mark.long

SETS = [
    "env.kind=fake", "env.image_size=16", "env.horizon=30",
    "dreamer_sac.use_real=false", "dreamer_sac.horizon=5",
    "sac.init_alpha=0.05",
    "train.total_steps=1200", "train.prefill=200", "train.train_ratio=1.0", "train.batch_size=8", "train.seq_len=8",
    "train.eval_every=0", "train.final_eval_episodes=20", "train.checkpoint_every=0", "train.log_every=200",
    "train.async_env=false", "train.threads=1", "train.tensorboard=false", "train.precision=fp32",
]


def random_policy_return(episodes: int = 20, seed: int = 0) -> float:
    env = FakeDrivingEnv(EnvConfig(kind="fake", image_size=16, horizon=30), "test")
    rng = np.random.default_rng(seed)
    total = 0.0
    for i in range(episodes):
        env.reset(options={"scenario": i})
        while True:
            _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
            total += r
            if term or trunc:
                break
    return total / episodes


def _break(monkeypatch, how: str) -> None:
    original = ds.imagined_nstep_targets
    if how == "eq19_sign":
        monkeypatch.setattr(ds, "imagined_nstep_targets", lambda r, c, v, g: original(-r, c, v, g))
    elif how == "no_bootstrap":
        monkeypatch.setattr(ds, "imagined_nstep_targets", lambda r, c, v, g: original(0.0 * r, c, v, g))
    elif how:
        raise ValueError(f"DREAMER_SAC_LEARNING_BREAK={how!r}: use eq19_sign or no_bootstrap")


def test_dreamer_sac_beats_random_on_the_fake_task(tmp_path, monkeypatch):
    _break(monkeypatch, os.environ.get("DREAMER_SAC_LEARNING_BREAK", ""))
    cfg = dreamer_sac.make_config("dreamer-sac", "debug", SETS, seed=0, device="cpu")
    summary = dreamer_sac.train(cfg, tmp_path / "run")
    learned = summary["final_eval"]["return_mean"]
    chance = random_policy_return()
    print(f"learned {learned:.1f} vs random {chance:.1f}; success {summary['final_eval']['success_rate']:.2f}")
    assert summary["counters"]["updates"] == 1000  # (1200 - 200) x train_ratio 1
    assert learned > chance + 20.0, f"Dreamer-SAC {learned:.1f} is not clearly above random {chance:.1f}"
