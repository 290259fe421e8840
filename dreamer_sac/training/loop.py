"""The training loop, built from parts handed in: an agent, a replay, an env factory, a logger.

It knows nothing of the method: every algorithm implements :class:`~dreamer_sac.agents.base.Agent`.
Per env step (paper Algorithm 1, one iteration per step at ``train_ratio = 1``)::

    obs_t --agent.act--> a_t --env.step_async--> [learner updates while the simulator steps]
          --env.step_wait--> (o_{t+1}, r_t parts, terminated, truncated)
    (train.overlap_env=false: step_async, step_wait, then the update, which has all cores to itself)
          --> replay row t = (o_t, a_t, r_t, terminated_t, truncated_t, is_first_t, is_last=0)
    at episode end also the final row (o_L, 0, 0, ..., is_last=1)   (layout: dreamer_sac/data.py)

The update that runs while the simulator steps sees the replay up to row t-1; that one-step lag is
the price of overlapping simulation with learning; without overlap (``train.overlap_env=false`` or
``train.async_env=false``) it is the same replay, as the row of step t is stored after its update.

:func:`build_trainer` builds the parts from a whole :class:`~dreamer_sac.presets.Config` (the
CLI, ``dreamer_sac.train`` and the tests call it); :class:`Trainer` itself only sees ``cfg.train``.
"""

from __future__ import annotations

import functools
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Mapping, Optional

import numpy as np
import torch

from dreamer_sac.agents.base import Agent, random_actions
from dreamer_sac.envs.workers import EnvFactory, LocalEnv, WorkerError
from dreamer_sac.data import ReplayRow
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.training.callbacks import (Evaluator, ModelSelection, PeriodicCheckpoint, PeriodicEvaluation,
                                            start_worker)
from dreamer_sac.training.checkpoint import latest_checkpoint, load_checkpoint, restore_rng, save_checkpoint
from dreamer_sac.training.config import TrainConfig
from dreamer_sac.training.evaluation import EpisodeStats
from dreamer_sac.utils.guards import NonFiniteError
from dreamer_sac.training.logger import Logger
from dreamer_sac.training.progress import Progress
from dreamer_sac.training.schedule import ConfigSchedule, ScheduleEntry
from dreamer_sac.utils.atomic import atomic_write_json, json_safe
from dreamer_sac.utils import timing
from dreamer_sac.utils.rundir import RunDir

SCRIPTED_PREFILL_NOISE = 0.1  # std of the Gaussian noise on train.prefill_policy=scripted actions

MakeEnv = Callable[[str], Callable[[], Any]]  # scenario set name -> picklable env factory


class TrainingStopped(RuntimeError):
    """Training stopped early for a reason the message names (e.g. a non-finite loss)."""


class _MeanAccumulator:
    def __init__(self):
        self.sums: Dict[str, float] = {}
        self.counts: Dict[str, int] = {}

    def add(self, metrics: Dict[str, float]) -> None:
        for k, v in metrics.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
            self.counts[k] = self.counts.get(k, 0) + 1

    def pop(self) -> Dict[str, float]:
        out = {k: self.sums[k] / self.counts[k] for k in self.sums}
        self.sums, self.counts = {}, {}
        return out


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


@dataclass
class _Episode:
    """What acting carries from one env step to the next within an episode."""

    obs: Dict[str, np.ndarray]
    prev_action: np.ndarray
    stats: EpisodeStats
    is_first: bool = True
    agent_state: Any = None
    prefill_speed_kmh: float = 0.0  # train.prefill_policy=scripted: this episode's target speed


@dataclass
class _Step:
    """One env step's outcome, before it is stored."""

    action: np.ndarray
    next_obs: Dict[str, np.ndarray]
    reward: float
    terminated: bool
    truncated: bool
    info: Dict[str, Any]


@dataclass
class ResumeState:
    """What a checkpoint restores into the trainer (the agent and replay are restored in place)."""

    step: int
    counters: Dict[str, Any]
    action_rng: Dict[str, Any]


def restore_training(run_dir, agent: Agent, replay: SequenceReplay) -> ResumeState:
    """Load the newest checkpoint of ``run_dir`` into ``agent`` (weights, optimisers, extra state)
    and ``replay`` (its rows up to the checkpoint, its sampling RNG), restore the global RNGs, and
    return the trainer's part (counters, action RNG, step)."""
    files = RunDir(run_dir)
    ckpt = latest_checkpoint(files.checkpoints)
    if ckpt is None:
        raise TrainingStopped(f"--resume {run_dir}: no checkpoint found under {files.checkpoints}")
    loaded = load_checkpoint(ckpt, {"agent": agent}, agent.optimizers())
    state = loaded["state"]
    agent.load_extra_state(loaded["extra_tensors"])
    replay.load(files.replay, upto=int(state["replay_rows"]))
    replay.set_rng_state(state["replay_rng"])
    restore_rng(loaded)
    return ResumeState(int(loaded["step"]), dict(state["counters"]), state["action_rng"])


class Trainer:
    """Trains ``agent`` on envs made by ``make_env(scenarios)``, storing rows in ``replay`` and
    metrics in ``logger``, as ``tcfg`` (a :class:`~dreamer_sac.training.config.TrainConfig`) says.

    ``run_dir`` receives checkpoints, the replay and the summary; ``seed`` seeds the env resets
    and the prefill actions; ``config`` (the resolved config as a dict) is saved in every
    checkpoint and names the run in the summary; ``resume`` continues from a checkpoint
    (:func:`restore_training`)."""

    def __init__(self, agent: Agent, replay: SequenceReplay, make_env: MakeEnv, logger: Logger, tcfg: TrainConfig,
                 *, run_dir, seed: int = 0, config: Optional[Mapping[str, Any]] = None, progress: bool = True,
                 minutes: Optional[float] = None, resume: Optional[ResumeState] = None,
                 schedule: Optional[ConfigSchedule] = None):
        self.agent, self.replay, self.make_env, self.logger, self.tcfg = agent, replay, make_env, logger, tcfg
        self.run_dir = Path(run_dir)
        self.files = RunDir(run_dir)
        self.seed = int(seed)
        self.config = dict(config or {})
        self.progress = progress
        self.minutes = minutes
        self.action_dim = replay.action_dim
        self.action_rng = np.random.default_rng(self.seed + 1)
        self.counters = {"step": 0, "updates": 0, "episodes": 0, "worker_restarts": 0, "dropped_episodes": 0,
                         "skipped_updates": 0, "wall_time": 0.0}
        if resume is not None:
            self.counters.update(resume.counters)
            self.action_rng.bit_generator.state = resume.action_rng
            self._close_open_episode()
        # on-policy agents learn from their own actions only: no random prefill for them
        self.prefill = 0 if agent.on_policy else tcfg.prefill
        self.evaluator = Evaluator(make_env, tcfg.env_timeout, self.counters, replay.reward_parts, tcfg.eval_workers)
        self.selection = ModelSelection.restored(tcfg, self.files, None if resume is None else resume.step)
        # after each env step, in this order (callbacks.py)
        self.callbacks = [PeriodicEvaluation(tcfg.eval_every, tcfg.eval_episodes, tcfg.total_steps), self.selection,
                          PeriodicCheckpoint(tcfg.checkpoint_every)]
        self._train_env = None
        self._pbar: Optional[Progress] = None
        self._acc = _MeanAccumulator()
        self.schedule = schedule
        if schedule is not None:
            schedule.on_change = self._schedule_changed

    # ------------------------------------------------------------------ main loop
    def run(self) -> Dict[str, Any]:
        """Train to ``total_steps`` (or the ``minutes`` deadline); returns the summary it saves."""
        self._start()
        stop_reason = "total_steps"
        try:
            while self.counters["step"] < self.tcfg.total_steps:
                if self._deadline is not None and time.perf_counter() > self._deadline:
                    stop_reason = "minutes"
                    break
                step = self._step()
                if step is None:  # the simulator worker failed: restarted, episode dropped
                    continue
                self._store(step)
                if step.terminated or step.truncated:
                    self._end_episode(step)
                else:
                    self._episode.obs, self._episode.is_first = step.next_obs, False
                    self._episode.prev_action = step.action.astype(np.float32)
                self._log_progress()
                for callback in self.callbacks:
                    callback.on_step(self, self.counters["step"])
        except NonFiniteError as exc:
            path = self._checkpoint()
            raise TrainingStopped(f"stopped at env step {self.counters['step']}: {exc}. The last good state is saved "
                                  f"in {path}; set train.nonfinite=skip to skip such updates instead.") from exc
        finally:
            self._pbar.close()
        return self._finish(stop_reason)

    # ------------------------------------------------------------------ the loop's helpers
    def _start(self) -> None:
        counters = self.counters
        self._start_wall = time.perf_counter() - counters["wall_time"]
        started = time.perf_counter()
        self._deadline = None if self.minutes is None else started + 60.0 * self.minutes
        self._pbar = Progress(self.tcfg.total_steps, counters["step"], self.minutes, self.config.get("algo", ""),
                              enabled=self.progress, started=started)
        self._train_env = self._make_train_env()
        obs, _ = self._train_env.reset(seed=self.seed + counters["step"])
        self._new_episode(obs)
        self._last_return = float("nan")
        self._last_log_step, self._last_log_time = counters["step"], time.perf_counter()

    def _new_episode(self, obs: Dict[str, np.ndarray]) -> None:
        self._episode = _Episode(obs, np.zeros(self.action_dim, np.float32), EpisodeStats(self.replay.reward_parts))
        if self.tcfg.prefill_policy == "scripted" and self.counters["step"] < self.prefill:
            # drawn only by the scripted prefill, so the random prefill's stream is unchanged
            self._episode.prefill_speed_kmh = float(self.tcfg.prefill_speed_kmh * self.action_rng.uniform(0.5, 1.5))

    def _act(self) -> np.ndarray:
        """The action at the current observation: random during prefill, else the agent's."""
        ep = self._episode
        if self.counters["step"] < self.prefill:
            ep.agent_state = None
            if self.tcfg.prefill_policy == "scripted":
                scripted = np.asarray(self._train_env.call("scripted_action", ep.prefill_speed_kmh), np.float32)
                noise = self.action_rng.normal(0.0, SCRIPTED_PREFILL_NOISE, self.action_dim)
                return np.clip(scripted + noise, -1.0, 1.0).astype(np.float32)
            return random_actions(self.action_rng, 1, self.action_dim)[0]
        action, ep.agent_state = self.agent.act({k: v[None] for k, v in ep.obs.items()}, ep.prev_action[None],
                                                np.array([ep.is_first or ep.agent_state is None]), ep.agent_state,
                                                explore=True)
        return action[0]

    def _step(self) -> Optional[_Step]:
        """Act, step the simulator and learn while it steps; None when the worker failed (it is
        restarted and the episode dropped)."""
        t_act = time.perf_counter()
        action = self._act()
        act_time = time.perf_counter() - t_act
        env = self._train_env
        try:
            env.step_async(action)
            if self.tcfg.overlaps_env:
                update_time = self._learn(self.counters["step"], self._acc)
            t_env = time.perf_counter()
            next_obs, reward, terminated, truncated, info = env.step_wait()
            env_wait = time.perf_counter() - t_env
            if not self.tcfg.overlaps_env:
                update_time = self._learn(self.counters["step"], self._acc)
        except WorkerError as exc:
            self._restart_train_env(exc)
            obs, _ = self._train_env.reset(seed=self.seed + self.counters["step"])
            self._new_episode(obs)
            return None
        self._acc.add({"time/act": act_time, "time/env_wait": env_wait, "time/update_total": update_time})
        return _Step(action, next_obs, reward, terminated, truncated, info)

    def _store(self, s: _Step) -> None:
        """The step's replay row, the on-policy agent's record, the episode's sums; one env step more."""
        ep = self._episode
        rewards = {k: s.info[k] for k in self.replay.reward_parts}
        self.replay.add(ReplayRow(ep.obs["image"], ep.obs["vector"], s.action, rewards, terminated=s.terminated,
                                  truncated=s.truncated, is_first=ep.is_first))
        self.agent.record(ep.obs, s.action, s.reward, s.terminated, s.truncated, s.next_obs)
        ep.stats.add(s.reward, s.info)
        self.counters["step"] += 1
        self._pbar.advance()

    def _end_episode(self, s: _Step) -> None:
        """The final-observation row, the episode's metrics, a reset."""
        self.replay.add(ReplayRow.final(s.next_obs, self.action_dim))
        self.counters["episodes"] += 1
        summary = self._episode.stats.summary()
        if s.info.get("start_m"):  # a random start (env.random_start): where along the route it began
            summary["start_m"] = float(s.info["start_m"])
        self._last_return = summary["return"]
        self.logger.log(self.counters["step"], {f"episode/{k}": v for k, v in summary.items()}, "train")
        obs, _ = self._train_env.reset()
        self._new_episode(obs)

    def _log_progress(self) -> None:
        """Every ``log_every`` steps: the mean update metrics and phase times, throughput, counters."""
        step, counters = self.counters["step"], self.counters
        if not self.tcfg.log_every or step - self._last_log_step < self.tcfg.log_every:
            return
        now = time.perf_counter()
        metrics = self._acc.pop()
        metrics.update(steps_per_s=(step - self._last_log_step) / max(now - self._last_log_time, 1e-9),
                       updates=counters["updates"], episodes=counters["episodes"],
                       replay_rows=len(self.replay), wall_time=now - self._start_wall)
        self.logger.log(step, metrics, "train")
        self._pbar.postfix(sps=f"{metrics['steps_per_s']:.1f}", ret=f"{self._last_return:.1f}",
                           upd=str(counters["updates"]))
        self._last_log_step, self._last_log_time = step, now

    def _schedule_changed(self, entry: ScheduleEntry, value: Any) -> None:
        print(f"[dreamer-sac] train.schedule: from env step {self.counters['step']}: {entry.key}={value!r}", flush=True)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            self.logger.log(self.counters["step"], {f"schedule/{entry.key}": float(value)}, "train")

    def _finish(self, stop_reason: str) -> Dict[str, Any]:
        """The last checkpoint, the final evaluation, the summary file."""
        tcfg, counters = self.tcfg, self.counters
        self._checkpoint()
        self._train_env.close()
        final_episodes = tcfg.eval_episodes if tcfg.final_eval_episodes is None else tcfg.final_eval_episodes
        self.selection.before_final(self)
        final = self.evaluate(final_episodes) if final_episodes > 0 else {}
        if final:
            self.logger.log(counters["step"], final, "eval")
        best = self.selection.evaluate_best(self, final, final_episodes) if self.selection.active else {}
        from dreamer_sac.utils.machine import machine_description

        result = {"stop_reason": stop_reason, "counters": dict(counters), "final_eval": final,
                  "machine": machine_description(), "algo": self.config.get("algo"),
                  "preset": self.config.get("preset"), "seed": self.seed,
                  "precision": getattr(self.agent, "precision", "fp32"), "precision_requested": tcfg.precision}
        if self.selection.active:
            result.update(**self.selection.summary(), best_eval=best)
        if self.schedule is not None and (self.schedule.applied or self.schedule.pending):
            result["schedule"] = {"applied": [{"step": s, "entry": e} for s, e in self.schedule.applied],
                                  "pending": [str(e) for e in self.schedule.pending]}
        atomic_write_json(self.files.summary, json_safe(result))
        return result

    # ------------------------------------------------------------------ persistence
    def _counters_now(self) -> Dict[str, Any]:
        """A copy of the counters with the wall time brought up to now: what every saved state records."""
        self.counters["wall_time"] = time.perf_counter() - self._start_wall
        return dict(self.counters)

    def _checkpoint(self) -> Path:
        """Replay first, then the checkpoint that names how many replay rows belong to it, so a
        kill between the two leaves the previous checkpoint consistent (extra rows are ignored)."""
        counters = self._counters_now()
        self.replay.save(self.files.replay)
        state = {"counters": counters, "replay_rows": int(self.replay.total_added),
                 "replay_rng": self.replay.rng_state(), "action_rng": self.action_rng.bit_generator.state,
                 "config": self.config}
        return save_checkpoint(self.files.checkpoints, self.counters["step"], {"agent": self.agent},
                               self.agent.optimizers(), self.agent.extra_state(), state,
                               keep=self.tcfg.keep_checkpoints)

    def _close_open_episode(self) -> None:
        """An episode cut off (by a kill or a dead simulator) ends at its last stored observation:
        the newest row becomes a final-observation row and its unfinished transition is dropped."""
        if len(self.replay) and not self.replay.newest_is_last():
            self.replay.mark_newest_last()
            self.counters["dropped_episodes"] += 1

    # ------------------------------------------------------------------ environments
    def _make_train_env(self):
        factory = self.make_env("train")
        env_class = getattr(factory, "env_class", None)
        if self.prefill and self.tcfg.prefill_policy == "scripted" and env_class is not None \
                and not callable(getattr(env_class, "scripted_action", None)):
            from dreamer_sac.config import ConfigError

            raise ConfigError(f"train.prefill_policy='scripted': the environment {env_class.__name__} has no "
                              f"scripted_action(speed_kmh) method; use train.prefill_policy=random or add one")
        if self.tcfg.async_env:
            return start_worker(factory, "train-env", self.tcfg.env_timeout, self.counters)
        return LocalEnv(factory)

    def _restart_train_env(self, error: Exception):
        self.counters["worker_restarts"] += 1
        self.logger.log(self.counters["step"], {"worker_restarts": self.counters["worker_restarts"],
                                                "dropped_episodes": self.counters["dropped_episodes"] + 1}, "train")
        if self.counters["worker_restarts"] > self.tcfg.max_worker_restarts:
            raise TrainingStopped(f"simulator worker failed {self.counters['worker_restarts']} times; last: {error}")
        print(f"[dreamer-sac] simulator worker failed ({error}); restarting it and dropping the episode", flush=True)
        self._close_open_episode()
        self._train_env.close()  # a fresh one, started as at the beginning (with _start_worker's retry)
        self._train_env = self._make_train_env()

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, episodes: int, scenarios: str = "test", video_path: Optional[Path] = None) -> Dict[str, float]:
        """The deterministic policy on ``episodes`` scenarios of the set (callbacks.Evaluator)."""
        return self.evaluator.evaluate(self.agent, episodes, scenarios, video_path)

    # ------------------------------------------------------------------ learning
    def _learn(self, step: int, acc: _MeanAccumulator) -> float:
        """Run the training iterations due at this env step (``train_ratio`` per step after prefill)."""
        t0 = time.perf_counter()
        tcfg, counters = self.tcfg, self.counters
        if self.schedule is not None:
            self.schedule.advance(step)  # train.schedule: changes due from this env step on
        if self.agent.on_policy:
            if self.agent.ready():
                acc.add(self._guarded_update())
                counters["updates"] += 1
            return time.perf_counter() - t0
        if step < self.prefill or len(self.replay) < tcfg.burn_in + tcfg.seq_len + 1:
            return 0.0
        due = math.floor((step - self.prefill + 1) * tcfg.train_ratio + 1e-9)
        while counters["updates"] + counters["skipped_updates"] < due:
            metrics = self._guarded_update()
            if metrics:
                acc.add(metrics)
                counters["updates"] += 1
        return time.perf_counter() - t0

    def _guarded_update(self) -> Dict[str, float]:
        """One ``agent.update`` with its phase times (``time/<phase>``, read from
        :mod:`dreamer_sac.utils.timing`); ``{}`` for an update skipped as non-finite."""
        try:
            metrics = self.agent.update(self.replay)
        except NonFiniteError as exc:
            timing.clear()  # the phases of the failed update are not logged
            if self.tcfg.nonfinite == "skip":
                self.counters["skipped_updates"] += 1
                self.logger.log(self.counters["step"], {"skipped_updates": self.counters["skipped_updates"]}, "train")
                return {}
            raise
        metrics.update({f"time/{k}": v for k, v in timing.pop().items()})
        return metrics

    def close(self) -> None:
        self.evaluator.close()
        if self._train_env is not None:
            self._train_env.close()
            self._train_env = None
        self.logger.close()


def build_trainer(cfg, agent: Agent, run_dir, progress: bool = True, minutes: Optional[float] = None,
                  resume: bool = False) -> Trainer:
    """A :class:`Trainer` for ``cfg`` (a :class:`~dreamer_sac.presets.Config`): the replay sized by
    ``cfg.train`` for ``cfg.env``'s layout (one column per reward part the environment declares), :class:`~dreamer_sac.envs.workers.EnvFactory` of
    ``cfg.env``, the run directory's logger; with ``resume``, restored from its newest checkpoint."""
    env_cfg, tcfg = cfg.env, cfg.train
    replay = SequenceReplay(tcfg.replay_rows, env_cfg.image_shape, env_cfg.vector_dim, env_cfg.action_dim,
                            seed=cfg.seed, reward_parts=env_cfg.reward_parts)
    state = restore_training(run_dir, agent, replay) if resume else None
    logger = Logger(run_dir, use_tensorboard=tcfg.tensorboard, resume_step=None if state is None else state.step)
    return Trainer(agent, replay, functools.partial(EnvFactory, env_cfg), logger, tcfg, run_dir=run_dir,
                   seed=cfg.seed, config=cfg.to_dict(), progress=progress, minutes=minutes, resume=state,
                   schedule=ConfigSchedule(cfg) if cfg.train.schedule else None)
