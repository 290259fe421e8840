"""One line describing the machine a run executes on (printed and saved by runs, grids, benchmarks)."""

from __future__ import annotations

import os
import platform
from typing import Optional, Set, Tuple


def read_cpuinfo() -> str:
    """The text of ``/proc/cpuinfo``; "" where it cannot be read (not Linux)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            return fh.read()
    except OSError:
        return ""


def cpuinfo_fields(cpuinfo: str) -> Tuple[str, Optional[Set[str]]]:
    """The first ``model name`` ("" if none) and the first ``flags`` line (None if none) of a
    ``/proc/cpuinfo`` text: the one parser of that file (also :func:`dreamer_sac.utils.precision.cpu_has_amx_bf16`)."""
    name, flags = "", None
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not name:
            name = value.strip()
        elif key == "flags" and flags is None:
            flags = set(value.split())
    return name, flags


def cpu_model(cpuinfo: Optional[str] = None) -> str:
    """The CPU's model name and whether it has AMX (bf16 matrix units: ``train.precision=auto``
    computes in bfloat16 only there), e.g. ``"AMD EPYC, no AMX"``; ``platform`` where
    ``/proc/cpuinfo`` is missing. Runs on different CPU models are not comparable at equal wall
    time: on a 2-core AMD EPYC the `cpu` preset's SAC ran 1.6x slower per update than on the 2-core
    Xeon of the earlier measurements (benchmarks/results/learning_cpu/README.md)."""
    name, flags = cpuinfo_fields(read_cpuinfo() if cpuinfo is None else cpuinfo)
    if not name:
        return platform.processor() or platform.machine()
    return f"{name}, {'AMX' if 'amx_bf16' in (flags or ()) else 'no AMX'}"


def machine_description() -> str:
    """``<cpu model, AMX or not>, <n> CPU cores, <gpu or "no GPU">, torch <version>``."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{cpu_model()}, {os.cpu_count()} CPU cores, {gpu}, torch {torch.__version__}"
