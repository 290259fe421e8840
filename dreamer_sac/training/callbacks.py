"""What the training loop does besides acting and learning, as clocks and callbacks it calls once
per env step (DreamerV3's ``when.Every``, Stable-Baselines3's ``EvalCallback``):

    Every(n, start, until)   a clock over env steps: due at the multiples of n in [start, until)
    Evaluator                the simulator workers that evaluate a policy, one kept per scenario set
    PeriodicEvaluation       train.eval_every: the deterministic policy on the test scenarios (eval/)
    ModelSelection           train.val_every: validate on the val maps, keep the best as RUN/best/
    PeriodicCheckpoint       train.checkpoint_every: checkpoint + replay (what --resume continues)

The loop calls ``callback.on_step(trainer, step)`` after each env step, in the order
evaluation, selection, checkpoint; at the end :class:`ModelSelection` validates the final policy
before the final test evaluation and evaluates the best after it (``Trainer._finish``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

from dreamer_sac.envs.config import SCENARIO_SETS
from dreamer_sac.envs.workers import EnvFactory, EnvWorker, WorkerError
from dreamer_sac.training.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from dreamer_sac.training.evaluation import evaluate_policy, summarize_episodes
from dreamer_sac.training.selection import Selection
from dreamer_sac.utils.atomic import atomic_write_json, json_safe

# Callbacks receive the training loop's Trainer (training/loop.py; not imported: loop imports this module).


class Every:
    """A clock over env steps: due at every multiple of ``every`` (0 = never) that is at least
    ``start`` and, with ``until``, below it."""

    def __init__(self, every: int, start: int = 0, until: Optional[int] = None):
        self.every, self.start, self.until = int(every), int(start), until

    def __call__(self, step: int) -> bool:
        return (self.every > 0 and step >= self.start and step % self.every == 0
                and (self.until is None or step < self.until))


def start_worker(factory: EnvFactory, name: str, timeout: float, counters: Dict[str, Any]) -> EnvWorker:
    """A simulator worker, started. MetaDrive's engine rarely dies while it starts (SIGSEGV before
    the first reset), so a failed start is counted in ``counters["worker_restarts"]`` and tried once
    more; a second failure in a row is the error."""
    try:
        return EnvWorker(factory, timeout=timeout, name=name)
    except WorkerError as exc:
        counters["worker_restarts"] += 1
        print(f"[dreamer-sac] {name} worker failed to start ({exc}); starting it again", flush=True)
        return EnvWorker(factory, timeout=timeout, name=name)


class Evaluator:
    """Deterministic-policy evaluations in simulator worker processes: up to ``workers`` per
    scenario set (no more than an evaluation's episodes), started on first use and kept; episodes
    go to the next free worker (evaluation.evaluate_policy). A worker that dies or hangs is
    replaced (through :func:`start_worker`) and the evaluation repeated once, counted in
    ``worker_restarts``."""

    def __init__(self, make_env: Callable[[str], EnvFactory], timeout: float, counters: Dict[str, Any],
                 reward_parts=None, workers: int = 1):
        self.make_env, self.timeout, self.counters, self.reward_parts = make_env, timeout, counters, reward_parts
        self.workers = max(1, int(workers))
        self._workers: Dict[str, List[EnvWorker]] = {}

    def worker_pool(self, scenarios: str, episodes: int) -> List[EnvWorker]:
        pool = self._workers.setdefault(scenarios, [])
        while len(pool) < min(self.workers, episodes):
            k = len(pool)
            pool.append(start_worker(self.make_env(scenarios), f"eval-{scenarios}-env" + (f"-{k}" if k else ""),
                                     self.timeout, self.counters))
        return pool[:min(self.workers, episodes)]

    def evaluate(self, agent, episodes: int, scenarios: str = "test", video_path: Optional[Path] = None
                 ) -> Dict[str, float]:
        def run(pool):
            return evaluate_policy(agent, pool, episodes, SCENARIO_SETS[scenarios][1], video_path=video_path,
                                   reward_parts=self.reward_parts)

        try:
            stats = run(self.worker_pool(scenarios, episodes))
        except WorkerError as exc:
            self.counters["worker_restarts"] += 1
            print(f"[dreamer-sac] evaluation worker failed ({exc}); restarting it and repeating the evaluation",
                  flush=True)
            for worker in self._workers.pop(scenarios):
                worker.close()
            stats = run(self.worker_pool(scenarios, episodes))
        return summarize_episodes(stats)

    def close(self) -> None:
        for pool in self._workers.values():
            for worker in pool:
                worker.close()
        self._workers = {}


class Callback:
    """Called by the loop after every env step; ``trainer`` gives access to the run's parts."""

    def on_step(self, trainer: "Trainer", step: int) -> None:  # pragma: no cover - interface
        pass


class PeriodicEvaluation(Callback):
    """``train.eval_every``: the policy on ``episodes`` test scenarios, logged under ``eval/``."""

    def __init__(self, every: int, episodes: int, total_steps: int):
        self.due, self.episodes = Every(every, until=total_steps), episodes

    def on_step(self, trainer: "Trainer", step: int) -> None:
        if self.due(step):
            trainer.logger.log(step, trainer.evaluate(self.episodes), "eval")


class PeriodicCheckpoint(Callback):
    """``train.checkpoint_every``: checkpoint and replay, the state ``--resume`` continues from."""

    def __init__(self, every: int):
        self.due = Every(every)

    def on_step(self, trainer: "Trainer", step: int) -> None:
        if self.due(step):
            trainer._checkpoint()


class ModelSelection(Callback):
    """``train.val_every`` (docs: Model selection; :mod:`dreamer_sac.training.selection`): from
    ``val_from`` on, every ``val_every`` env steps and once at the end, the policy on
    ``val_episodes`` scenarios of the ``val`` set; a new best is saved as RUN/best/ (weights and
    extra state, no optimiser: it is for evaluation, not resuming), every validation in
    RUN/selection.json; at the end the best's test evaluation (``best_eval``)."""

    def __init__(self, every: int, start: int, episodes: int, total_steps: int, selection: Selection):
        self.every, self.start, self.episodes = every, start, episodes
        self.due = Every(every, start, total_steps)
        self.selection = selection

    @classmethod
    def restored(cls, tcfg, files, resume_step: Optional[int]) -> "ModelSelection":
        """A fresh selection, or on resume the run's own up to the resumed step (selection.py)."""
        selection = Selection()
        if resume_step is not None and files.selection.is_file():
            saved = Selection.from_dict(json.loads(files.selection.read_text()))
            ckpt = latest_checkpoint(files.best) if files.best.is_dir() else None
            saved_step = None if ckpt is None else int(load_checkpoint(ckpt, None, None, strict=False)["step"])
            selection = saved.rewound(resume_step, saved_step)
        return cls(tcfg.val_every, tcfg.val_from, tcfg.val_episodes, tcfg.total_steps, selection)

    @property
    def active(self) -> bool:
        return self.every > 0

    def on_step(self, trainer: "Trainer", step: int) -> None:
        if self.due(step):
            self.validate(trainer)

    def before_final(self, trainer: "Trainer") -> None:
        """The final policy is a candidate too."""
        if self.active and trainer.counters["step"] >= self.start:
            self.validate(trainer)

    def validate(self, trainer: "Trainer") -> None:
        step = trainer.counters["step"]
        if self.selection.validated(step):
            return
        metrics = trainer.evaluate(self.episodes, scenarios="val")
        trainer.logger.log(step, metrics, "val")
        if self.selection.add(step, metrics):
            save_checkpoint(trainer.files.best, step, {"agent": trainer.agent}, None, trainer.agent.extra_state(),
                            {"counters": trainer._counters_now(), "config": trainer.config, "val": metrics}, keep=1,
                            include_rng=False)
        atomic_write_json(trainer.files.selection, json_safe(self.selection.to_dict("val", self.episodes)))

    def evaluate_best(self, trainer: "Trainer", final: Dict[str, float], episodes: int) -> Dict[str, float]:
        """The test evaluation of the best validated policy: the final one's when it is the best,
        else the best's weights are loaded (after the final checkpoint, so nothing is lost)."""
        best_step = self.selection.best_step
        if best_step is None or episodes <= 0:
            return {}
        if best_step == trainer.counters["step"]:
            return dict(final)
        loaded = load_checkpoint(latest_checkpoint(trainer.files.best), {"agent": trainer.agent}, None, strict=False)
        trainer.agent.load_extra_state(loaded["extra_tensors"])
        best = trainer.evaluate(episodes)
        trainer.logger.log(trainer.counters["step"],
                           {"best_step": best_step, **{f"best/{k}": v for k, v in best.items()}}, "eval")
        return best

    def summary(self) -> Dict[str, Any]:
        return {"best_step": self.selection.best_step, "best_val": self.selection.best}
