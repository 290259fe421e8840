"""Model selection on the ``val`` scenarios (``train.val_every``; not in the paper).

The trainer evaluates its current policy every ``train.val_every`` env steps (from
``train.val_from`` on, and once more at the end) on the ``val`` scenario set: map seeds that are
neither training nor test scenarios (envs/config.py). The policy with the highest mean validation
return is kept as ``RUN/best/``; its test evaluation is the run's ``best_eval`` next to the final
policy's ``final_eval``. This is what Stable-Baselines3's ``EvalCallback(best_model_save_path=...)``
does, on held-out maps so that the test scenarios never choose the policy they score.

:class:`Selection` is the bookkeeping, pure and JSON-able (``RUN/selection.json``)::

    sel = Selection()
    sel.add(15000, {"return_mean": 210.0, ...})   # -> True: the first is the best so far
    sel.add(18000, {"return_mean": 190.0, ...})   # -> False
    sel.best                                       # {"step": 15000, "return_mean": 210.0, ...}
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional

METRIC = "return_mean"  # what selects: the mean validation return
KEPT = ("return_mean", "return_std", "success_rate", "route_completion_mean", "avg_speed_kmh", "end_time_out")


@dataclass
class Selection:
    """The validation history of a run and its best entry (highest ``return_mean``; on a tie the
    earlier policy stays, so a flat stretch does not move the choice)."""

    history: List[Dict[str, float]] = field(default_factory=list)
    best_step: Optional[int] = None

    @property
    def best(self) -> Optional[Dict[str, float]]:
        for entry in self.history:
            if entry["step"] == self.best_step:
                return entry
        return None

    def validated(self, step: int) -> bool:
        return any(entry["step"] == step for entry in self.history)

    def add(self, step: int, metrics: Mapping[str, float]) -> bool:
        """Record the validation at env ``step``; True when it is the new best."""
        value = float(metrics[METRIC])
        if not math.isfinite(value):
            raise ValueError(f"validation {METRIC} at step {step} is {value}")
        entry = {"step": int(step), **{k: float(metrics[k]) for k in KEPT if k in metrics}}
        self.history.append(entry)
        best = self.best
        if best is None or value > best[METRIC]:
            self.best_step = int(step)
            return True
        return False

    def rewound(self, step: int, saved_best_step: Optional[int]) -> "Selection":
        """The selection of a run resumed at env ``step``: validations after it are dropped (the
        resumed run does them again). The best stays only if it is still in the history and its
        weights are what ``RUN/best/`` holds (``saved_best_step``); otherwise there is no best
        yet, and the next validation saves one."""
        kept = [dict(e) for e in self.history if e["step"] <= step]
        out = Selection(kept, None)
        if saved_best_step is not None and any(e["step"] == saved_best_step for e in kept):
            top = max(kept, key=lambda e: (e[METRIC], -e["step"]))
            if top["step"] == saved_best_step:
                out.best_step = saved_best_step
        return out

    def to_dict(self, scenarios: str, episodes: int) -> Dict[str, Any]:
        return {"metric": METRIC, "scenarios": scenarios, "episodes": int(episodes), "best_step": self.best_step,
                "best": self.best, "history": self.history}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Selection":
        return cls([dict(e) for e in data.get("history", [])], data.get("best_step"))
