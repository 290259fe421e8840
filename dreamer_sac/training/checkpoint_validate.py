"""Validation of a checkpoint before anything is loaded: every file's size and sha256, the
safetensors parse, and every module key / shape and optimiser group / state shape compared with
the live objects, so that a mismatch raises one :class:`CheckpointError` naming the file (and
key) and leaves every module untouched. Part of :mod:`dreamer_sac.training.checkpoint`."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Dict, Mapping

import safetensors.torch
import torch

from dreamer_sac.training.checkpoint_codec import STATE_FILE, CheckpointError, _decode


def _read_tensors(path: Path, meta: Mapping[str, Any]) -> Dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(path, "missing")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(path, f"unreadable ({e})") from None
    try:
        want_bytes, want_sha = int(meta["bytes"]), str(meta["sha256"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(path, f"{STATE_FILE} has no valid size/checksum entry for this file") from None
    if len(data) != want_bytes:
        raise CheckpointError(path, f"size {len(data)} bytes, expected {want_bytes} (truncated or replaced)")
    if hashlib.sha256(data).hexdigest() != want_sha:
        raise CheckpointError(path, "sha256 mismatch (corrupt or replaced file)")
    try:
        tensors = safetensors.torch.load(data)
    except Exception as e:  # SafetensorError and friends: never fall back to another loader
        raise CheckpointError(path, f"not a valid safetensors file ({e})") from None
    return tensors


def _load_modules(path: Path, doc: dict, tensors: Dict[str, torch.Tensor], modules: Mapping[str, torch.nn.Module], strict: bool) -> None:
    saved = doc.get("modules")
    if not isinstance(saved, dict):
        raise CheckpointError(path.parent / STATE_FILE, "no module list")
    by_module: Dict[str, Dict[str, torch.Tensor]] = {}
    for key, t in tensors.items():
        name, sep, sub = key.partition("/")
        if not sep:
            raise CheckpointError(path, f"unexpected key {key!r} (not '<module>/<key>')")
        by_module.setdefault(name, {})[sub] = t
    if strict:
        extra = sorted((set(by_module) | set(saved)) - set(modules))
        if extra:
            raise CheckpointError(path, f"holds modules {extra} that were not given (pass strict=False to ignore)")
    # Check everything first so that a mismatch leaves every module untouched.
    for name, module in modules.items():
        if name not in by_module and name not in saved:
            raise CheckpointError(path, f"module {name!r} is not in the checkpoint (has {sorted(saved)})")
        got = by_module.get(name, {})
        want = module.state_dict()
        missing = [k for k in want if k not in got]
        unexpected = [k for k in got if k not in want]
        if missing:
            raise CheckpointError(path, f"missing key {name}/{missing[0]!s} ({len(missing)} missing)")
        if unexpected:
            raise CheckpointError(path, f"unexpected key {name}/{unexpected[0]!s} ({len(unexpected)} unexpected)")
        for k, v in want.items():
            if isinstance(v, torch.Tensor) and tuple(got[k].shape) != tuple(v.shape):
                raise CheckpointError(path, f"key {name}/{k} has shape {tuple(got[k].shape)} in the file, module expects {tuple(v.shape)}")
    for name, module in modules.items():
        try:
            module.load_state_dict(by_module.get(name, {}), strict=True)
        except Exception as e:
            raise CheckpointError(path, f"module {name!r}: {e}") from None


_PARAM_SHAPED_STATE = ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "momentum_buffer", "square_avg", "acc_delta", "sum", "grad_avg", "ax", "prev", "mu_product")


def _load_optimizers(path: Path, doc: dict, tensors: Dict[str, torch.Tensor], optimizers: Mapping[str, torch.optim.Optimizer], strict: bool) -> None:
    saved = doc.get("optimizers")
    if not isinstance(saved, dict):
        raise CheckpointError(path.parent / STATE_FILE, "no optimizer list")
    if strict:
        extra = sorted(set(saved) - set(optimizers))
        if extra:
            raise CheckpointError(path, f"holds optimizers {extra} that were not given (pass strict=False to ignore)")
    decoded = {}
    for name, opt in optimizers.items():
        if name not in saved:
            raise CheckpointError(path, f"optimizer {name!r} is not in the checkpoint (has {sorted(saved)})")
        sd = _decode(saved[name], tensors, str(path))
        if not isinstance(sd, dict) or "state" not in sd or "param_groups" not in sd:
            raise CheckpointError(path, f"optimizer {name!r}: malformed state dict")
        groups = opt.param_groups
        if len(sd["param_groups"]) != len(groups) or any(
            len(g["params"]) != len(s["params"]) for g, s in zip(groups, sd["param_groups"])
        ):
            raise CheckpointError(
                path,
                f"optimizer {name!r}: parameter groups {[len(s['params']) for s in sd['param_groups']]} in the file "
                f"vs {[len(g['params']) for g in groups]} live",
            )
        for g, s in zip(groups, sd["param_groups"]):
            for p, pid in zip(g["params"], s["params"]):
                for k, v in (sd["state"].get(pid) or {}).items():
                    if k in _PARAM_SHAPED_STATE and isinstance(v, torch.Tensor) and tuple(v.shape) != tuple(p.shape):
                        raise CheckpointError(path, f"key {name}/state/{pid}/{k} has shape {tuple(v.shape)}, parameter has {tuple(p.shape)}")
        decoded[name] = sd
    for name, opt in optimizers.items():
        try:
            opt.load_state_dict(decoded[name])
        except Exception as e:
            raise CheckpointError(path, f"optimizer {name!r}: {e}") from None
