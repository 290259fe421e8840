"""The training loop, built from parts handed in: an env (worker), an agent, a replay, a logger.

It knows nothing of the method: every algorithm implements :class:`~dreamer_sac.agents.base.Agent`.
Per env step (paper Algorithm 1, one iteration per step at ``train_ratio = 1``)::

    obs_t --agent.act--> a_t --env.step_async--> [learner updates while the simulator steps]
          --env.step_wait--> (o_{t+1}, r_t parts, terminated, truncated)
          --> replay row t = (o_t, a_t, r_t, terminated_t, truncated_t, is_first_t, is_last=0)
    at episode end also the final row (o_L, 0, 0, ..., is_last=1)   (layout: dreamer_sac/data.py)

The update that runs while the simulator steps sees the replay up to row t-1; that one-step lag is
the price of overlapping simulation with learning (``train.async_env=false`` removes it).
"""

from __future__ import annotations

import math
import random
import time
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
import torch

from dreamer_sac.agents.base import Agent, random_actions
from dreamer_sac.envs.config import SCENARIO_SETS
from dreamer_sac.envs.workers import EnvFactory, EnvWorker, LocalEnv, WorkerError
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.training.checkpoint import latest_checkpoint, load_checkpoint, restore_rng, save_checkpoint
from dreamer_sac.training.evaluation import EpisodeStats, evaluate_policy, summarize_episodes
from dreamer_sac.utils.guards import NonFiniteError
from dreamer_sac.training.logger import Logger
from dreamer_sac.utils.atomic import atomic_write_json, json_safe
from dreamer_sac.utils import timing
from dreamer_sac.utils.rundir import RunDir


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


class Trainer:
    def __init__(self, cfg, agent: Agent, run_dir: Path, progress: bool = True, minutes: Optional[float] = None,
                 resume: bool = False):
        self.cfg = cfg
        self.tcfg = cfg.train
        self.agent = agent
        self.run_dir = Path(run_dir)
        self.files = RunDir(run_dir)
        self.progress = progress
        self.minutes = minutes
        env_cfg = cfg.env
        self.replay = SequenceReplay(self.tcfg.replay_rows, env_cfg.image_shape, env_cfg.vector_dim,
                                     env_cfg.action_dim, seed=cfg.seed)
        self.action_rng = np.random.default_rng(cfg.seed + 1)
        self.counters = {"step": 0, "updates": 0, "episodes": 0, "worker_restarts": 0, "dropped_episodes": 0,
                         "skipped_updates": 0, "wall_time": 0.0}
        resume_step = None
        if resume:
            resume_step = self._restore()
        self.logger = Logger(self.run_dir, use_tensorboard=self.tcfg.tensorboard, resume_step=resume_step)
        # on-policy agents learn from their own actions only: no random prefill for them
        self.prefill = 0 if agent.on_policy else self.tcfg.prefill
        self._eval_worker: Optional[EnvWorker] = None
        self._train_env = None

    # ------------------------------------------------------------------ persistence
    def _checkpoint(self) -> Path:
        """Replay first, then the checkpoint that names how many replay rows belong to it, so a
        kill between the two leaves the previous checkpoint consistent (extra rows are ignored)."""
        self.replay.save(self.files.replay)
        state = {"counters": dict(self.counters), "replay_rows": int(self.replay.total_added),
                 "replay_rng": self.replay.rng_state(), "action_rng": self.action_rng.bit_generator.state,
                 "config": self.cfg.to_dict()}
        return save_checkpoint(self.files.checkpoints, self.counters["step"], {"agent": self.agent},
                               self.agent.optimizers(), self.agent.extra_state(), state,
                               keep=self.tcfg.keep_checkpoints)

    def _restore(self) -> int:
        ckpt = latest_checkpoint(self.files.checkpoints)
        if ckpt is None:
            raise TrainingStopped(f"--resume {self.run_dir}: no checkpoint found under {self.files.checkpoints}")
        loaded = load_checkpoint(ckpt, {"agent": self.agent}, self.agent.optimizers())
        state = loaded["state"]
        self.agent.load_extra_state(loaded["extra_tensors"])
        self.counters.update(state["counters"])
        self.replay.load(self.files.replay, upto=int(state["replay_rows"]))
        self.replay.set_rng_state(state["replay_rng"])
        self.action_rng.bit_generator.state = state["action_rng"]
        restore_rng(loaded)
        self._close_open_episode()
        return int(loaded["step"])

    def _close_open_episode(self) -> None:
        """An episode cut off (by a kill or a dead simulator) ends at its last stored observation:
        the newest row becomes a final-observation row and its unfinished transition is dropped."""
        if len(self.replay) and not self.replay.newest_is_last():
            self.replay.mark_newest_last()
            self.counters["dropped_episodes"] += 1

    # ------------------------------------------------------------------ environments
    def _make_train_env(self):
        factory = EnvFactory(self.cfg.env, "train")
        if self.tcfg.async_env:
            return EnvWorker(factory, timeout=self.tcfg.env_timeout, name="train-env")
        return LocalEnv(factory)

    def _eval_env(self) -> EnvWorker:
        if self._eval_worker is None:
            self._eval_worker = EnvWorker(EnvFactory(self.cfg.env, "test"), timeout=self.tcfg.env_timeout, name="eval-env")
        return self._eval_worker

    def _restart_train_env(self, error: Exception):
        self.counters["worker_restarts"] += 1
        self.logger.log(self.counters["step"], {"worker_restarts": self.counters["worker_restarts"],
                                                "dropped_episodes": self.counters["dropped_episodes"] + 1}, "train")
        if self.counters["worker_restarts"] > self.tcfg.max_worker_restarts:
            raise TrainingStopped(f"simulator worker failed {self.counters['worker_restarts']} times; last: {error}")
        print(f"[dreamer-sac] simulator worker failed ({error}); restarting it and dropping the episode", flush=True)
        self._close_open_episode()
        if hasattr(self._train_env, "restart"):
            self._train_env.restart()
        else:
            self._train_env.close()
            self._train_env = self._make_train_env()

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, episodes: int, scenarios: str = "test", video_path: Optional[Path] = None) -> Dict[str, float]:
        """Deterministic policy on ``episodes`` scenarios of the set, in a worker process. A worker
        that dies or hangs is restarted and the evaluation repeated once (counted in the logs)."""
        worker = self._eval_env() if scenarios == "test" else EnvWorker(EnvFactory(self.cfg.env, scenarios),
                                                                       timeout=self.tcfg.env_timeout, name="eval-env")
        try:
            try:
                stats = evaluate_policy(self.agent, worker, episodes, SCENARIO_SETS[scenarios][1], video_path=video_path)
            except WorkerError as exc:
                self.counters["worker_restarts"] += 1
                print(f"[dreamer-sac] evaluation worker failed ({exc}); restarting it and repeating the evaluation",
                      flush=True)
                worker.restart()
                stats = evaluate_policy(self.agent, worker, episodes, SCENARIO_SETS[scenarios][1], video_path=video_path)
        finally:
            if scenarios != "test":
                worker.close()
        return summarize_episodes(stats)

    # ------------------------------------------------------------------ main loop
    def run(self) -> Dict[str, Any]:
        tcfg, counters = self.tcfg, self.counters
        start_wall = time.perf_counter() - counters["wall_time"]
        deadline = None if self.minutes is None else time.perf_counter() + 60.0 * self.minutes
        self._train_env = self._make_train_env()
        env = self._train_env
        acc = _MeanAccumulator()
        pbar = None
        if self.progress:
            from tqdm import tqdm

            pbar = tqdm(total=tcfg.total_steps, initial=counters["step"], unit="step", dynamic_ncols=True,
                        desc=f"{self.cfg.algo}")
        obs, _ = env.reset(seed=self.cfg.seed + counters["step"])
        is_first, prev_action, agent_state = True, np.zeros(self.cfg.env.action_dim, np.float32), None
        episode = EpisodeStats()
        last_return = float("nan")
        last_log_step, last_log_time = counters["step"], time.perf_counter()
        stop_reason = "total_steps"
        try:
            while counters["step"] < tcfg.total_steps:
                step = counters["step"]
                if deadline is not None and time.perf_counter() > deadline:
                    stop_reason = "minutes"
                    break
                # ---- act
                t_act = time.perf_counter()
                if step < self.prefill:
                    action = random_actions(self.action_rng, 1, self.cfg.env.action_dim)[0]
                    agent_state = None
                else:
                    action, agent_state = self.agent.act({k: v[None] for k, v in obs.items()}, prev_action[None],
                                                         np.array([is_first or agent_state is None]), agent_state,
                                                         explore=True)
                    action = action[0]
                act_time = time.perf_counter() - t_act
                # ---- step the simulator; learn meanwhile
                try:
                    env.step_async(action)
                    update_time = self._learn(step, acc)
                    t_env = time.perf_counter()
                    next_obs, reward, terminated, truncated, info = env.step_wait()
                    env_wait = time.perf_counter() - t_env
                except WorkerError as exc:
                    self._restart_train_env(exc)
                    obs, _ = env.reset(seed=self.cfg.seed + step)
                    is_first, prev_action, agent_state, episode = True, np.zeros_like(prev_action), None, EpisodeStats()
                    continue
                acc.add({"time/act": act_time, "time/env_wait": env_wait, "time/update_total": update_time})
                self.replay.add(obs["image"], obs["vector"], action, info["r_eff"], info["r_lane"], info["r_term"],
                                float(terminated), float(truncated), float(is_first), 0.0)
                self.agent.record(obs, action, reward, terminated, truncated, next_obs)
                episode.add(reward, info)
                counters["step"] = step = step + 1
                if terminated or truncated:
                    zero = np.zeros_like(action)
                    self.replay.add(next_obs["image"], next_obs["vector"], zero, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
                    counters["episodes"] += 1
                    summary = episode.summary()
                    last_return = summary["return"]
                    self.logger.log(step, {f"episode/{k}": v for k, v in summary.items()}, "train")
                    obs, _ = env.reset()
                    is_first, prev_action, agent_state, episode = True, np.zeros_like(prev_action), None, EpisodeStats()
                else:
                    obs, is_first, prev_action = next_obs, False, action.astype(np.float32)
                # ---- bookkeeping
                if pbar is not None:
                    pbar.update(1)
                if tcfg.log_every and step - last_log_step >= tcfg.log_every:
                    now = time.perf_counter()
                    metrics = acc.pop()
                    metrics.update(steps_per_s=(step - last_log_step) / max(now - last_log_time, 1e-9),
                                   updates=counters["updates"], episodes=counters["episodes"],
                                   replay_rows=len(self.replay), wall_time=now - start_wall)
                    self.logger.log(step, metrics, "train")
                    if pbar is not None:
                        pbar.set_postfix(sps=f"{metrics['steps_per_s']:.1f}", ret=f"{last_return:.1f}",
                                         upd=counters["updates"])
                    last_log_step, last_log_time = step, now
                if tcfg.eval_every and step % tcfg.eval_every == 0 and step < tcfg.total_steps:
                    self.logger.log(step, self.evaluate(tcfg.eval_episodes), "eval")
                if tcfg.checkpoint_every and step % tcfg.checkpoint_every == 0:
                    counters["wall_time"] = time.perf_counter() - start_wall
                    self._checkpoint()
        except NonFiniteError as exc:
            counters["wall_time"] = time.perf_counter() - start_wall
            path = self._checkpoint()
            raise TrainingStopped(f"stopped at env step {counters['step']}: {exc}. The last good state is saved in "
                                  f"{path}; set train.nonfinite=skip to skip such updates instead.") from exc
        finally:
            if pbar is not None:
                pbar.close()
        counters["wall_time"] = time.perf_counter() - start_wall
        self._checkpoint()
        env.close()
        final_episodes = tcfg.eval_episodes if tcfg.final_eval_episodes is None else tcfg.final_eval_episodes
        final = self.evaluate(final_episodes) if final_episodes > 0 else {}
        if final:
            self.logger.log(counters["step"], final, "eval")
        from dreamer_sac.utils.machine import machine_description

        result = {"stop_reason": stop_reason, "counters": dict(counters), "final_eval": final,
                  "machine": machine_description(), "algo": self.cfg.algo, "preset": self.cfg.preset,
                  "seed": self.cfg.seed, "precision": getattr(self.agent, "precision", "fp32"),
                  "precision_requested": self.cfg.train.precision}
        atomic_write_json(self.files.summary, json_safe(result))
        return result

    def _learn(self, step: int, acc: _MeanAccumulator) -> float:
        """Run the training iterations due at this env step (``train_ratio`` per step after prefill)."""
        t0 = time.perf_counter()
        tcfg, counters = self.tcfg, self.counters
        if self.agent.on_policy:
            if self.agent.ready():
                acc.add(self._guarded_update())
                counters["updates"] += 1
            return time.perf_counter() - t0
        if step < self.prefill or len(self.replay) < tcfg.seq_len + 1:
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
        if self._eval_worker is not None:
            self._eval_worker.close()
            self._eval_worker = None
        if self._train_env is not None:
            self._train_env.close()
            self._train_env = None
        self.logger.close()
