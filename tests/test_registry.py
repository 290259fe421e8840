"""The algorithm registry: a toy algorithm registered from outside the package (here: its agent,
its config dataclass and one ``register`` call, nothing else) is listed by ``ALGOS``, accepted by
``Config`` and the CLI, gets its own config block (``--set toy_bc.lr=...``, ``dreamer-sac config``,
config.json) and its per-preset blocks, and trains, checkpoints and evaluates through the
``dreamer-sac train`` / ``eval`` code path on the simulator-free task."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Dict

import numpy as np
import pytest
import torch
from torch import nn

from dreamer_sac.agents import registry
from dreamer_sac.agents.base import Agent, obs_to_tensors
from dreamer_sac.cli import build_parser
from dreamer_sac.cli import main as cli_main
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import ALGOS, resolve
from dreamer_sac.training.logger import read_metrics

TOY = "toy-bc"


class ToyBehaviourCloning(Agent):
    """A tanh-linear policy on the vector observation, regressed onto the replay's actions."""

    algo = TOY

    def __init__(self, vector_dim: int, action_dim: int, lr: float, batch_size: int, device):
        super().__init__(device)
        self.policy = nn.Linear(vector_dim, action_dim).to(self.device)
        self.opt = torch.optim.Adam(self.policy.parameters(), lr=lr)
        self.batch_size = batch_size

    def act(self, obs, prev_action, is_first, state, explore):
        _image, vector = obs_to_tensors(obs, self.device)
        with torch.no_grad():
            action = torch.tanh(self.policy(vector))
        if explore:
            action = (action + 0.1 * torch.randn_like(action)).clamp(-1.0, 1.0)
        return action.cpu().numpy().astype(np.float32), state

    def update(self, replay) -> Dict[str, float]:
        batch = replay.sample_transitions(self.batch_size, self.device)
        loss = (torch.tanh(self.policy(batch.vector[:, 0])) - batch.action[:, 0]).pow(2).mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return {"toy/loss": float(loss.item())}

    def optimizers(self):
        return {"policy": self.opt}


@dataclass
class ToyConfig:
    lr: float = field(default=1e-3, metadata={"range": "> 0", "help": "Adam step size of the toy policy."})
    batch_size: int = field(default=32, metadata={"range": ">= 1", "help": "Transitions per update."})

    CONFIG_BLOCK = "toy_bc"

    def validate(self):
        from dreamer_sac.config import check_fields

        check_fields(self)


def _build(cfg, device, shape):
    return ToyBehaviourCloning(shape["vector_dim"], shape["action_dim"], cfg.toy_bc.lr, cfg.toy_bc.batch_size, device)


@pytest.fixture
def toy():
    spec = registry.register(registry.AlgoSpec(TOY, _build, "behaviour cloning (test only)", compare=False,
                                               config=("toy_bc", ToyConfig),
                                               presets={"debug": {"toy_bc": {"batch_size": 8},
                                                                  "train": {"log_every": 10}}}))
    yield spec
    registry.unregister(TOY)


def test_the_papers_four_are_registered():
    assert tuple(ALGOS) == ("dreamer-sac", "dreamerv3", "sac", "ppo")
    assert registry.world_model_algos() == ("dreamer-sac", "dreamerv3")
    assert registry.compare_algos() == tuple(ALGOS)
    with pytest.raises(ValueError, match="already registered"):
        registry.register(registry.AlgoSpec("sac", _build))


def test_a_registered_algorithm_is_listed_everywhere(toy):
    assert TOY in ALGOS and list(ALGOS)[-1] == TOY
    assert TOY not in registry.compare_algos()
    cfg = resolve(TOY, "debug")
    assert cfg.algo == TOY and cfg.toy_bc.batch_size == 8 and cfg.train.log_every == 10  # its preset blocks
    assert cfg.to_dict()["toy_bc"] == {"lr": 1e-3, "batch_size": 8}
    assert list(cfg.to_dict())[-2:] == ["toy_bc", "train"]  # the algorithms' blocks sit before train
    assert resolve(TOY, "debug", ["toy_bc.lr=0.01"]).toy_bc.lr == 0.01
    with pytest.raises(ConfigError, match=r"toy_bc.lr=-1.0: must be > 0"):
        resolve(TOY, "debug", ["toy_bc.lr=-1"])
    with pytest.raises(ConfigError, match="'nope' is not in toy_bc"):
        resolve(TOY, "debug", ["toy_bc.nope=1"])
    assert build_parser().parse_args(["train", "--algo", TOY]).algo == TOY


def test_a_config_block_belongs_to_one_algorithm(toy):
    @dataclass
    class Other:
        x: int = 0

    with pytest.raises(ValueError, match="config block 'toy_bc' is already 'toy-bc'"):
        registry.register(registry.AlgoSpec("toy-2", _build, config=("toy_bc", Other)))
    assert "toy-2" not in ALGOS


def test_the_papers_algorithms_own_their_blocks_and_preset_blocks():
    blocks = registry.config_blocks()
    assert list(blocks) == ["dreamer_sac", "dreamerv3", "sac_baseline", "ppo"]
    assert registry.get("ppo").config == ("ppo", blocks["ppo"])
    # an algorithm's preset block applies to its own runs only
    assert resolve("ppo", "debug").ppo.rollout_steps == 64
    assert resolve("dreamer-sac", "debug").ppo.rollout_steps == blocks["ppo"]().rollout_steps
    assert resolve("dreamer-sac", "debug").dreamer_sac.horizon == 3


def test_an_unregistered_algorithm_is_a_config_error():
    with pytest.raises(ConfigError, match="allowed values"):
        resolve(TOY, "debug")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--algo", TOY])


def test_a_toy_algorithm_trains_checkpoints_and_evaluates_through_the_cli(toy, tmp_path):
    out = tmp_path / "run"
    sets = ["env.kind=fake", "train.async_env=false", "train.total_steps=60", "train.prefill=20",
            "train.checkpoint_every=30", "train.log_every=20", "train.train_ratio=0.5"]
    argv = ["train", "--algo", TOY, "--preset", "debug", "--out", str(out), "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    assert cli_main(argv) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["algo"] == TOY and summary["counters"]["step"] == 60
    assert json.loads((out / "config.json").read_text())["toy_bc"]["batch_size"] == 8
    assert json.loads((out / "run_info.json").read_text())["precision"] == "fp32"
    assert summary["counters"]["updates"] == 20  # (60 - 20) * 0.5
    losses = [r["train/toy/loss"] for r in read_metrics(out / "metrics.jsonl") if "train/toy/loss" in r]
    assert losses and all(np.isfinite(losses))
    assert summary["final_eval"]["episodes"] == 1
    # the checkpoint loads back into the toy agent and evaluates like any other run
    assert cli_main(["eval", str(out), "--scenarios", "test", "--episodes", "1"]) == 0
    result = json.loads((out / "eval_test.json").read_text())
    assert result["algo"] == TOY and result["summary"]["episodes"] == 1


def test_every_preset_keeps_the_papers_real_targets_and_tau():
    """Issue 12: 10-step real targets with tau 0.05 for Dreamer-SAC's cpu preset were measured and
    reverted (60 minutes, seed 0: 98.4 against 284.5); every preset keeps Eq. 18 and tau 0.005."""
    for algo in ("dreamer-sac", "sac"):
        for preset in ("cpu", "paper", "debug"):
            cfg = resolve(algo, preset)
            assert (cfg.dreamer_sac.real_nstep, cfg.sac.tau) == (1, 0.005), (algo, preset)
    # the switch is one --set away
    cfg = resolve("dreamer-sac", "cpu", ["sac.tau=0.05", "dreamer_sac.real_nstep=10"])
    assert (cfg.dreamer_sac.real_nstep, cfg.sac.tau) == (10, 0.05)


def test_random_starts_are_dreamer_sacs_cpu_preset_only():
    """Issue 12 (2026-12-20): the cpu preset of Dreamer-SAC starts a quarter of its training resets
    at a random point of the route (3 seeds on the AMD EPYC: 285.7 / 82% against 243.8 / 61%); the
    baselines were not screened with it and every other preset keeps the paper's starts."""
    for algo in ALGOS:
        for preset in ("cpu", "paper", "debug"):
            want = 0.25 if (algo, preset) == ("dreamer-sac", "cpu") else 0.0
            assert resolve(algo, preset).env.random_start == want, (algo, preset)
    # a --set comes after the per-algorithm block: the paper's starts are one flag away
    assert resolve("dreamer-sac", "cpu", ["env.random_start=0"]).env.random_start == 0.0
    assert resolve("sac", "cpu", ["env.random_start=0.25"]).env.random_start == 0.25


def test_world_model_lr_3e4_is_dreamer_sacs_cpu_preset_only():
    """Issue 12, cause 4 (2026-12-21): Dreamer-SAC's cpu preset trains its world model at 3e-4 (3 seeds
    on the AMD EPYC, pre-registered rule in final_wmlr3e4_6c8a999/plan.md); the paper's 1e-4 stays for
    every other (algorithm, preset), the DreamerV3 baseline's cpu preset included (not screened)."""
    for algo in ALGOS:
        for preset in ("cpu", "paper", "debug"):
            want = 3e-4 if (algo, preset) == ("dreamer-sac", "cpu") else 1e-4
            assert resolve(algo, preset).world_model.lr == want, (algo, preset)
    # the block only sets the learning rate: the world model's sizes stay the cpu preset's
    assert resolve("dreamer-sac", "cpu").world_model.cnn_depth == resolve("dreamerv3", "cpu").world_model.cnn_depth == 16
    # a --set comes after the per-algorithm block: the paper's rate is one flag away
    assert resolve("dreamer-sac", "cpu", ["world_model.lr=1e-4"]).world_model.lr == 1e-4
    assert resolve("dreamerv3", "cpu", ["world_model.lr=3e-4"]).world_model.lr == 3e-4


def test_image_48_is_dreamer_sacs_cpu_preset_only():
    """Issue 12, cause 4 (2026-12-21): Dreamer-SAC's cpu preset sees a 48x48 image (3 seeds on the AMD
    EPYC, pre-registered rule in final_img48_030b857/plan.md); the other algorithms' cpu preset keeps
    64, the paper preset 84 and the debug preset 32."""
    for algo in ALGOS:
        for preset, size in (("cpu", 64), ("paper", 84), ("debug", 32)):
            want = 48 if (algo, preset) == ("dreamer-sac", "cpu") else size
            assert resolve(algo, preset).env.image_size == want, (algo, preset)
    # the per-algorithm block adds the key: the random starts beside it stay
    assert resolve("dreamer-sac", "cpu").env.random_start == 0.25
    # the view stays 60 m wide: only the pixel count changes
    assert resolve("dreamer-sac", "cpu").env.topdown_range == resolve("sac", "cpu").env.topdown_range
    # a --set comes after the per-algorithm block: 64x64 is one flag away
    assert resolve("dreamer-sac", "cpu", ["env.image_size=64"]).env.image_size == 64
