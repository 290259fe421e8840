"""Process-wide memory-allocator setting for CPU training (standard library only).

Kept free of torch and of the rest of the package so that the SheepRL side of
``benchmarks/iteration.py`` (its own virtual environment) can load this file by path and get
exactly the same setting.
"""

from __future__ import annotations

import ctypes
import os
import sys

ENV_VAR = "DREAMER_SAC_KEEP_FREED_MEMORY"


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the system.

    An iteration allocates and frees tens of large activation tensors (tens of MB each at the
    paper's sizes). By default glibc serves each with a fresh ``mmap`` and unmaps it on free, so
    every iteration page-faults (and zeroes) gigabytes again; on the 2-core VM this cost about a
    tenth of an iteration (docs/performance.md). With ``M_MMAP_MAX = 0`` and a high trim
    threshold the freed blocks are reused. Process-wide; resident memory then stays at the
    iteration's peak instead of dropping between iterations. No-op (False) off glibc or with the
    environment variable ``DREAMER_SAC_KEEP_FREED_MEMORY=0``.
    """
    if not sys.platform.startswith("linux") or os.environ.get(ENV_VAR, "1") == "0":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
        return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):
        return False
