"""The training progress bar: env steps toward ``train.total_steps``, or, with a wall-clock budget
(``--minutes M``), the elapsed minutes toward M with the env steps done beside them (the run ends
at whichever comes first, so an env-step ETA would be wrong)."""

from __future__ import annotations

import time
from typing import Any, Optional


class Progress:
    def __init__(self, total_steps: int, step: int, minutes: Optional[float] = None, desc: str = "",
                 enabled: bool = True, file: Any = None, started: Optional[float] = None):
        self.minutes, self.step = minutes, int(step)
        self._extra = ""
        self._started = time.perf_counter() if started is None else started
        self._bar = None
        if not enabled:
            return
        from tqdm import tqdm

        if minutes is None:
            self._bar = tqdm(total=total_steps, initial=step, unit="step", dynamic_ncols=True, desc=desc, file=file)
        else:
            budget = tqdm.format_interval(60.0 * minutes)
            fmt = "{desc}: {percentage:3.0f}%|{bar}| {elapsed} of " + f"{budget} ({minutes:g} min)" + "{postfix}"
            self._bar = tqdm(total=60.0 * minutes, unit="s", dynamic_ncols=True, desc=desc, bar_format=fmt, file=file)
            self._bar.set_postfix_str(self._steps_text(), refresh=False)

    def _steps_text(self) -> str:
        return f"{self.step:,} env steps" + (f", {self._extra}" if self._extra else "")

    def advance(self, steps: int = 1) -> None:
        self.step += steps
        if self._bar is None:
            return
        if self.minutes is None:
            self._bar.update(steps)
        else:
            elapsed = min(time.perf_counter() - self._started, self._bar.total)
            self._bar.set_postfix_str(self._steps_text(), refresh=False)
            self._bar.update(elapsed - self._bar.n)

    def postfix(self, **values: str) -> None:
        if self._bar is None:
            return
        self._extra = ", ".join(f"{k}={v}" for k, v in values.items())
        self._bar.set_postfix_str(self._steps_text() if self.minutes is not None else self._extra)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
