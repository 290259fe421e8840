"""Config changes at fixed env steps during one run (``train.schedule``).

An entry ``"STEP:KEY=VALUE"`` sets the config field ``KEY`` to ``VALUE`` for every update after
env step ``STEP`` (the updates of steps ``STEP, STEP+1, ...``; prefill steps count)::

    --set 'train.schedule=["30000:dreamer_sac.real_nstep=10","30000:sac.tau=0.05"]'

Only the fields the algorithm reads afresh at every update may change: its registry entry lists
them (``AlgoSpec.live_keys``); anything else (a network size, a learning rate baked into an
optimiser) is a config error before the run starts, as is a value the field's own validation
rejects. The change is made in place on the run's config blocks, which the agent holds (the
agent reads ``cfg.dreamer_sac.real_nstep`` and ``cfg.sac.tau`` when it uses them), and is
printed and logged (``train/schedule/<key>`` for a number). A resumed run re-applies every entry
whose step it has passed, so it continues with the values it had.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Callable, List, Optional, Sequence, Tuple

from dreamer_sac.config import ConfigError, set_path

__all__ = ["ScheduleEntry", "parse_schedule", "check_schedule", "ConfigSchedule"]


@dataclass(frozen=True)
class ScheduleEntry:
    step: int  # the first env step whose updates see the new value
    key: str  # dotted config key
    value: str  # as written; coerced to the field's type when applied

    def __str__(self) -> str:
        return f"{self.step}:{self.key}={self.value}"


def parse_schedule(entries: Sequence[str]) -> List[ScheduleEntry]:
    """``["30000:sac.tau=0.05", ...]`` -> entries sorted by step (stable: equal steps keep their order).
    A malformed entry is a :class:`ConfigError` naming it and the expected form."""
    out: List[ScheduleEntry] = []
    for text in entries:
        form = f"train.schedule entry {text!r}: expected STEP:KEY=VALUE, e.g. 30000:sac.tau=0.05"
        if not isinstance(text, str) or ":" not in text or "=" not in text.split(":", 1)[1]:
            raise ConfigError(form)
        step_text, change = text.split(":", 1)
        key, value = (part.strip() for part in change.split("=", 1))
        try:
            step = int(step_text.strip().replace("_", ""))
        except ValueError:
            raise ConfigError(form + f" (STEP {step_text.strip()!r} is not an integer)") from None
        if step < 0:
            raise ConfigError(f"train.schedule entry {text!r}: STEP must be >= 0")
        if not key or not value:
            raise ConfigError(form)
        out.append(ScheduleEntry(step, key, value))
    return sorted(out, key=lambda e: e.step)


def check_schedule(cfg, live_keys: Sequence[str]) -> None:
    """Every entry of ``cfg.train.schedule`` names one of ``live_keys`` and gives a value that the
    config accepts; checked by applying the entries in order to a copy of ``cfg`` and validating it."""
    entries = parse_schedule(cfg.train.schedule)
    if not entries:
        return
    trial = copy.deepcopy(cfg)
    trial.train.schedule = []
    for entry in entries:
        if entry.key not in live_keys:
            allowed = ", ".join(live_keys) if live_keys else "none"
            raise ConfigError(f"train.schedule entry '{entry}': {entry.key} cannot change during a run of "
                              f"algo={cfg.algo} (it is read once, when the agent is built); keys that can: {allowed}")
        try:
            set_path(trial, entry.key, entry.value)
            trial.validate()
        except ConfigError as exc:
            raise ConfigError(f"train.schedule entry '{entry}': {exc}") from None


class ConfigSchedule:
    """The run's pending entries; :meth:`advance` applies those due at an env step to ``cfg``.

    ``on_change(entry, value)`` is told of each change (the trainer prints and logs it)."""

    def __init__(self, cfg, on_change: Optional[Callable[[ScheduleEntry, Any], None]] = None):
        self.cfg = cfg
        self.pending: List[ScheduleEntry] = parse_schedule(cfg.train.schedule)
        self.applied: List[Tuple[int, str]] = []  # (env step it was applied at, entry)
        self.on_change = on_change

    def advance(self, step: int) -> List[ScheduleEntry]:
        """Apply (in order) every pending entry with ``entry.step <= step``; returns them."""
        due = [e for e in self.pending if e.step <= step]
        if not due:
            return []
        self.pending = [e for e in self.pending if e.step > step]
        for entry in due:
            set_path(self.cfg, entry.key, entry.value)
            value = self.cfg
            for part in entry.key.split("."):
                value = getattr(value, part)
            self.applied.append((int(step), str(entry)))
            if self.on_change is not None:
                self.on_change(entry, value)
        return due
