"""Compute precision of the networks: float32, or bfloat16 mixed precision (``torch.autocast``).

``train.precision`` is ``auto``, ``fp32`` or ``bf16``; :func:`resolve_precision` turns it into
``"fp32"`` or ``"bf16"`` for a device:

- ``auto`` -> ``bf16`` on CUDA when ``torch.cuda.is_bf16_supported()``, ``bf16`` on a CPU with
  AMX-BF16 tiles (Intel Sapphire Rapids and later: oneDNN runs bf16 convolutions and matmuls on
  AMX, 2-3x faster than float32), else ``fp32``. A CPU without AMX would run bf16 through
  emulation or AVX-512 BF16 dot products: no reliable gain, so ``auto`` keeps float32 there.
- ``bf16`` -> ``bf16``; an error on a CUDA device without bf16 support; on a CPU without AMX it
  runs (correct, probably slower) with a warning.

Mixed precision only changes the *compute* dtype of the ops that autocast lowers (convolutions,
transposed convolutions, Linear/matmul); parameters, gradients, optimiser state, losses and the
distribution math stay float32 (docs/performance.md, "Mixed precision").
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from typing import ContextManager, Union

import torch

from dreamer_sac.utils.machine import cpuinfo_fields, read_cpuinfo

PRECISIONS = ("auto", "fp32", "bf16")
RESOLVED = ("fp32", "bf16")

__all__ = ["PRECISIONS", "RESOLVED", "cpu_has_amx_bf16", "cuda_bf16_supported", "resolve_precision", "autocast"]


@functools.lru_cache(maxsize=None)
def cpu_has_amx_bf16() -> bool:
    """True when this CPU has AMX with bf16 support (and the kernel lets processes use it).

    Linux lists the ``amx_bf16`` flag in /proc/cpuinfo; elsewhere (or if that file cannot be
    read) torch's own cpuinfo probe ``torch.cpu._is_amx_tile_supported()`` decides (every
    shipping AMX CPU has the bf16 unit). ``torch.backends.cpu.get_cpu_capability()`` is not
    enough: it reports ``AVX512`` on AMX machines too.
    """
    flags = cpuinfo_fields(read_cpuinfo())[1]
    if flags is not None:
        return "amx_bf16" in flags
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    try:
        return bool(probe()) if probe is not None else False
    except Exception:  # pragma: no cover - exotic builds
        return False


def cuda_bf16_supported() -> bool:
    return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())


def resolve_precision(name: str, device: Union[str, torch.device]) -> str:
    """``auto | fp32 | bf16`` -> ``fp32 | bf16`` for ``device`` (see the module docstring)."""
    from dreamer_sac.config import ConfigError

    if name not in PRECISIONS:
        raise ConfigError(f"train.precision={name!r}: allowed values are {list(PRECISIONS)}")
    device = torch.device(device)
    if device.type not in ("cpu", "cuda"):
        if name == "bf16":
            raise ConfigError(f"train.precision=bf16: supported on cpu and cuda only, not on device {device}")
        return "fp32"
    if name == "fp32":
        return "fp32"
    fast = cuda_bf16_supported() if device.type == "cuda" else cpu_has_amx_bf16()
    if name == "auto":
        return "bf16" if fast else "fp32"
    # explicit bf16
    if device.type == "cuda" and not fast:
        raise ConfigError("train.precision=bf16: this CUDA device does not support bfloat16 "
                          "(torch.cuda.is_bf16_supported() is False); use train.precision=fp32 or auto")
    if device.type == "cpu" and not fast:
        warnings.warn("train.precision=bf16 on a CPU without AMX-BF16: it runs, but probably slower than fp32 "
                      "(train.precision=auto picks fp32 here)", RuntimeWarning, stacklevel=2)
    return "bf16"


def autocast(precision: str, device: Union[str, torch.device]) -> ContextManager:
    """``torch.autocast(device.type, dtype=torch.bfloat16)`` for ``bf16``, else a no-op context."""
    if precision == "bf16":
        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
    if precision != "fp32":
        raise ValueError(f"precision must be a resolved 'fp32' or 'bf16', got {precision!r}")
    return contextlib.nullcontext()
