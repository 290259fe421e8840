"""The checkpoint file names, :class:`CheckpointError` and the value codec of ``state.json``:
JSON-able forms of nested values with their tensors stored beside them in safetensors (tensors,
numpy arrays, tuples, non-string dict keys and non-finite floats round-trip exactly; nothing is
ever unpickled). Part of :mod:`dreamer_sac.training.checkpoint`, which re-exports the public names."""

from __future__ import annotations

import math
import os
import re
from typing import Any, Dict, Mapping, Union

import numpy as np
import torch

PathLike = Union[str, os.PathLike]

FORMAT = "dreamer_sac.checkpoint/1"
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optim.safetensors"
EXTRA_FILE = "extra.safetensors"
STATE_FILE = "state.json"
LATEST_FILE = "latest"
TENSOR_FILES = (MODEL_FILE, OPTIM_FILE, EXTRA_FILE)
_CKPT_RE = re.compile(r"^ckpt_(\d+)$")
# JSON encodings of values that plain JSON cannot hold; a dict using one of these keys itself is
# stored in the "__dict__" pair form so it can never be confused with an encoded value.
_MARKERS = ("__tensor__", "__ndarray__", "__tuple__", "__float__", "__dict__")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, corrupt, foreign or does not match the live objects."""

    def __init__(self, path: PathLike, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# ---------------------------------------------------------------------------- value encoding
def _cpu_copy(t: torch.Tensor) -> torch.Tensor:
    t = t.detach()
    t = t.cpu() if t.device.type != "cpu" else t.clone()  # own storage: safetensors rejects sharing
    return t.contiguous()


def _encode(obj: Any, key: str, tensors: Dict[str, torch.Tensor]) -> Any:
    """JSON-able form of ``obj``; tensors go to ``tensors`` under unique keys derived from ``key``."""

    def new_key(k: str) -> str:
        out, i = k, 1
        while out in tensors:
            out, i = f"{k}#{i}", i + 1
        return out

    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else {"__float__": repr(f)}
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, torch.Tensor):
        k = new_key(key)
        tensors[k] = _cpu_copy(obj)
        return {"__tensor__": k}
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError(f"{key}: object arrays cannot be stored in a checkpoint")
        k = new_key(key)
        tensors[k] = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {"__ndarray__": k}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, f"{key}/{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, f"{key}/{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) and k not in _MARKERS for k in obj):
            return {k: _encode(v, f"{key}/{k}", tensors) for k, v in obj.items()}
        return {"__dict__": [[_encode(k, f"{key}/k{i}", tensors), _encode(v, f"{key}/{k}", tensors)] for i, (k, v) in enumerate(obj.items())]}
    raise TypeError(f"{key}: cannot store a {type(obj).__name__} in a checkpoint (use JSON types or tensors)")


def _decode(obj: Any, tensors: Dict[str, torch.Tensor], where: str) -> Any:
    if isinstance(obj, list):
        return [_decode(v, tensors, where) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if len(obj) == 1:
        (mark, val), = obj.items()
        if mark in ("__tensor__", "__ndarray__"):
            if not isinstance(val, str) or val not in tensors:
                raise CheckpointError(where, f"tensor {val!r} referenced by {STATE_FILE} is missing")
            return tensors[val] if mark == "__tensor__" else tensors[val].numpy()
        if mark == "__tuple__":
            return tuple(_decode(v, tensors, where) for v in val)
        if mark == "__float__":
            return float(val)
        if mark == "__dict__":
            return {_hashable(_decode(k, tensors, where)): _decode(v, tensors, where) for k, v in val}
    return {k: _decode(v, tensors, where) for k, v in obj.items()}


def _hashable(k: Any) -> Any:
    return tuple(_hashable(x) for x in k) if isinstance(k, (list, tuple)) else k


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")

