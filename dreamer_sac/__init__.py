"""Dreamer-SAC: Soft Actor-Critic on the latent states of a DreamerV3-style world model.

Importing the package registers the task ``DreamerSAC/MetaDrive-CC-v0`` with gymnasium and
imports neither torch nor MetaDrive (each function imports what it needs). The public API
(documented with a runnable example in docs/api.md)::

    env    = dreamer_sac.make_env(scenarios="test")                 # the paper's task (gymnasium)
    cfg    = dreamer_sac.make_config("dreamer-sac", "debug")        # a resolved, validated config
    result = dreamer_sac.train(cfg, "runs/mine")                    # train in this process
    run    = dreamer_sac.load("runs/mine")                          # config, agent, step, run_dir
    policy = dreamer_sac.Policy(run.agent); action = policy.act(obs)
    scores = dreamer_sac.evaluate(run, scenarios="test", seeds="5000-5009", traffic_density=0.3)
    imag   = dreamer_sac.imagine(run.agent, context, actions)       # open-loop world-model rollout
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Dict, Mapping, NamedTuple, Optional, Sequence, Union

from dreamer_sac.envs import ENV_ID  # registers DreamerSAC/MetaDrive-CC-v0 with gymnasium

__version__ = "0.1.0"

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from dreamer_sac.agents.base import Agent
    from dreamer_sac.envs.config import EnvConfig, ScenarioSet
    from dreamer_sac.envs.driving import MetaDriveCCEnv
    from dreamer_sac.experiments.imagination import Imagination
    from dreamer_sac.presets import Config

__all__ = ["ENV_ID", "LoadedRun", "Policy", "build_agent", "evaluate", "imagine", "load", "make_config", "make_env",
           "train", "__version__"]


def make_env(config: Optional["EnvConfig"] = None, scenarios: Union[str, "ScenarioSet"] = "train",
             **env_overrides: Any) -> "MetaDriveCCEnv":
    """The driving task as a gymnasium env in this process (one per process: MetaDrive's rule).

    ``config``: an :class:`~dreamer_sac.envs.config.EnvConfig` (default: the paper's task), e.g.
    ``run.config.env``; ``scenarios``: ``train``/``test``/``long`` or a ``ScenarioSet`` (any range of
    map seeds); ``env_overrides``: EnvConfig fields, e.g. ``traffic_density=0.3``.
    Same as ``gymnasium.make(dreamer_sac.ENV_ID, config=..., scenarios=...)`` without wrappers.
    """
    from dreamer_sac.envs.driving import MetaDriveCCEnv

    return MetaDriveCCEnv(config, scenarios=scenarios, **env_overrides)


def make_config(algo: str = "dreamer-sac", preset: str = "cpu", overrides: Union[Sequence[str], Mapping[str, Any]] = (),
                seed: Optional[int] = None, device: Optional[str] = None) -> "Config":
    """The resolved config of ``algo`` (dreamer-sac, dreamerv3, sac, ppo) and ``preset`` (paper,
    cpu, debug) with ``overrides`` (``["dreamer_sac.horizon=10"]`` or a mapping); a
    :class:`~dreamer_sac.config.ConfigError` names any bad key or value."""
    from dreamer_sac.presets import resolve

    return resolve(algo, preset, overrides, seed=seed, device=device)


def build_agent(config: "Config", device: Optional[str] = None) -> "Agent":
    """A freshly initialised agent for ``config`` (``config.algo``) on ``device`` (default: ``config.device``)."""
    from dreamer_sac.agents import make_agent
    from dreamer_sac.agents.base import resolve_device

    return make_agent(config, resolve_device(device or config.device))


class LoadedRun(NamedTuple):
    """A trained agent with its config: what :func:`load` returns."""

    config: "Config"
    agent: "Agent"
    step: int  # env steps of the loaded checkpoint
    run_dir: Any  # pathlib.Path of the run directory


def load(path, device: Optional[str] = None) -> LoadedRun:
    """Load a run directory (its newest checkpoint), ``RUN/best`` (the validation-selected policy of
    a run trained with ``train.val_every``) or one checkpoint directory, in eval mode.
    Loading never executes code from the files; a missing or corrupt checkpoint raises
    :class:`~dreamer_sac.config.ConfigError` / ``CheckpointError`` naming the file."""
    from dreamer_sac.training.run import load_agent

    cfg, agent, step, run_dir = load_agent(path, device=device)
    return LoadedRun(cfg, agent, step, run_dir)


class Policy:
    """Acting with an agent one observation at a time: keeps the recurrent state, the previous
    action and the episode-start flag. ``explore=False`` is the deterministic evaluation policy.

        policy = Policy(run.agent); obs, _ = env.reset(); policy.reset()
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
    """

    def __init__(self, agent: "Agent", explore: bool = False):
        self.agent = agent
        self.explore = explore
        self.reset()

    def reset(self) -> None:
        """Call at every episode start."""
        import numpy as np

        self._state = self.agent.initial_state(1)
        self._first = True
        self._prev = None
        self._np = np

    def act(self, obs: Mapping[str, "np.ndarray"]) -> "np.ndarray":
        """``obs`` = {"image": (C, H, W) uint8, "vector": (V,)} -> action (2,) in [-1, 1]."""
        np = self._np
        if self._prev is None:
            self._prev = np.zeros((1, 2), np.float32)
        action, self._state = self.agent.act({k: np.asarray(v)[None] for k, v in obs.items()}, self._prev,
                                             np.array([self._first]), self._state, explore=self.explore)
        self._prev, self._first = np.asarray(action, np.float32), False
        return np.asarray(action[0], np.float32)


def train(config: "Config", run_dir, minutes: Optional[float] = None, progress: bool = False,
          overwrite: bool = False) -> Dict[str, Any]:
    """Train ``config`` in this process, writing the run directory as ``dreamer-sac train --out``
    does, through the same function (config.json, run_info.json, metrics.jsonl, checkpoints/, replay/,
    train_summary.json). Returns the
    summary: ``counters``, ``final_eval`` (test metrics; empty when ``train.final_eval_episodes=0``),
    ``stop_reason``; with ``train.val_every`` also ``best_step``, ``best_val`` and ``best_eval`` (the
    validation-selected policy, saved as ``RUN/best``). Load the result with :func:`load`."""
    from dreamer_sac.training.run import start_run

    return start_run(config, run_dir, overwrite=overwrite, minutes=minutes, progress=progress,
                     held=f"{run_dir} already holds a run: pass overwrite=True to start afresh")


def evaluate(run: Union[LoadedRun, str, Any], scenarios: str = "test", episodes: Optional[int] = None,
             seeds: Optional[str] = None, map: Optional[str] = None, traffic_density: Optional[float] = None,
             env_overrides: Sequence[str] = (), video_path=None, workers: Optional[int] = None) -> Dict[str, Any]:
    """Deterministic-policy evaluation in a simulator worker process, as ``dreamer-sac eval``.

    ``run``: a :class:`LoadedRun` or a run/checkpoint path. ``scenarios`` picks the base set;
    ``seeds`` (``"5000-5049"``), ``map`` (block sequence), ``traffic_density`` and
    ``env_overrides`` (``["env.horizon=200", "env.metadrive.accident_prob=0.5"]``) change the task,
    all checked before the simulator starts. ``episodes`` defaults to one per scenario; ``workers``
    simulator processes drive them side by side (default: the run's ``train.eval_workers``).
    Returns {"task": what was evaluated, "summary": the paper's metrics, "episodes": per episode
    incl. end state, route completion and last speed, "seconds"}.
    """
    from dreamer_sac.training.evaluation import evaluate as _evaluate
    from dreamer_sac.training.evaluation import make_eval_task

    if not isinstance(run, LoadedRun):
        run = load(run)
    task = make_eval_task(run.config.env, scenarios, seeds=seeds, map=map, traffic_density=traffic_density,
                          sets=env_overrides)
    return _evaluate(run.agent, task, episodes, video_path=video_path, timeout=run.config.train.env_timeout,
                     workers=run.config.train.eval_workers if workers is None else workers)


def imagine(agent_or_world_model: Any, context: Mapping[str, Any], actions, sample: bool = False) -> "Imagination":
    """Roll the world model out open-loop from a real context under given actions.

    ``context``: {"image": (c, C, H, W) uint8, "vector": (c, V), "action": (c-1, 2)}: c real
    observations and the actions between them; ``actions``: (H, 2) from the last context
    observation on. Returns an :class:`~dreamer_sac.experiments.imagination.Imagination`:
    predicted ``image`` (H+1, C, H, W) uint8 / ``vector`` (index 0 = the last context observation,
    k = after k actions), and per action the predicted ``reward`` (+ each reward part the
    environment declares: ``r_eff``, ``r_lane``, ``r_term`` by default, all in ``parts``) and
    continue probability ``cont`` (H,). A leading batch dim is kept if given.
    """
    from dreamer_sac.experiments.imagination import imagine as _imagine

    return _imagine(agent_or_world_model, context, actions, sample=sample)
