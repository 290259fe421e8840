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


def cpuinfo_values(cpuinfo: str, keys) -> dict:
    """The first value of each of ``keys`` in a ``/proc/cpuinfo`` text (keys that do not occur are
    left out): the one parser of that file."""
    out = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key in keys and key not in out:
            out[key] = value.strip()
    return out


def cpuinfo_fields(cpuinfo: str) -> Tuple[str, Optional[Set[str]]]:
    """The first ``model name`` ("" if none) and the first ``flags`` line (None if none) of a
    ``/proc/cpuinfo`` text (also :func:`dreamer_sac.utils.precision.cpu_has_amx_bf16`)."""
    v = cpuinfo_values(cpuinfo, ("model name", "flags"))
    return v.get("model name", ""), (set(v["flags"].split()) if "flags" in v else None)


def cpu_model(cpuinfo: Optional[str] = None) -> str:
    """The CPU's model name, family and model numbers, its widest vector unit and whether it has
    AMX (bf16 matrix units: ``train.precision=auto`` computes in bfloat16 only there), e.g.
    ``"AMD EPYC (family 25, model 17), AVX-512 with bf16, no AMX"``; ``platform`` where
    ``/proc/cpuinfo`` is missing. Runs on different CPUs are not comparable at equal wall time: on
    a 2-core AMD EPYC the `cpu` preset's SAC ran 1.6x slower per update than on the 2-core Xeon of
    the earlier measurements; and two hosts that both called themselves "AMD EPYC" (one with
    AVX-512, family 25 model 17, one without) ran the same config and seed at different speeds and
    with different float rounding, so the runs parted early (lab/README.md).
    The numbers and the vector unit tell such hosts apart."""
    text = read_cpuinfo() if cpuinfo is None else cpuinfo
    v = cpuinfo_values(text, ("model name", "cpu family", "model", "flags"))
    name, flags = v.get("model name", ""), set(v.get("flags", "").split())
    if not name:
        return platform.processor() or platform.machine()
    if "cpu family" in v and "model" in v:
        name += f" (family {v['cpu family']}, model {v['model']})"
    if "avx512f" in flags:
        isa = "AVX-512 with bf16" if "avx512_bf16" in flags else "AVX-512"
    else:
        isa = "AVX2" if "avx2" in flags else "no AVX2"
    return f"{name}, {isa}, {'AMX' if 'amx_bf16' in flags else 'no AMX'}"


def machine_description() -> str:
    """``<cpu model, AMX or not>, <n> CPU cores, <gpu or "no GPU">, torch <version>``."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{cpu_model()}, {os.cpu_count()} CPU cores, {gpu}, torch {torch.__version__}"
