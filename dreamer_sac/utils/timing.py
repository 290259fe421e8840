"""The one profiling timer of the package: wall time per named phase of a training iteration.

The math code marks its phases and passes no timer around::

    from dreamer_sac.utils import timing
    with timing.phase("critic"):
        ...

and whoever runs the iteration reads the totals afterwards: the trainer logs ``timing.pop()``
after every update as ``time/<phase>`` (``time/sample``, ``time/world_model``,
``time/imagination``, ``time/critic``, ``time/actor``, ...); ``benchmarks/iteration.py`` reads it
the same way. Totals accumulate per name until popped. When CUDA is in use the phase boundaries
synchronise the device, so that GPU timings are honest.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Dict, Iterator

import torch

__all__ = ["phase", "pop", "clear"]

_totals: Dict[str, float] = {}


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


@contextmanager
def phase(name: str) -> Iterator[None]:
    """Add the wall time of the ``with`` block to the phase ``name`` (also when it raises)."""
    _sync()
    t0 = time.perf_counter()
    try:
        yield
    finally:
        _sync()
        _totals[name] = _totals.get(name, 0.0) + time.perf_counter() - t0


def pop() -> Dict[str, float]:
    """The seconds per phase since the last ``pop`` (or ``clear``), and reset them."""
    out = dict(_totals)
    _totals.clear()
    return out


def clear() -> None:
    """Drop the totals (e.g. of an update that was skipped)."""
    _totals.clear()
