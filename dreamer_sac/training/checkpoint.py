"""Safe, atomic training checkpoints (safetensors + JSON only; nothing is ever unpickled).

Layout of ``<run_dir>/``::

    latest                      text file naming the newest complete checkpoint ("ckpt_000012000")
    ckpt_000012000/
        model.safetensors       every module's state dict, keys "<module>/<state-dict key>"
        optim.safetensors       optimiser tensors (Adam moments, step counters, ...)
        extra.safetensors       caller's extra tensors ("extra/<name>"), tensors inside `state`
                                ("state/..."), torch/CUDA RNG states ("rng/...")
        state.json              format, step, caller's state, optimiser structure (param groups,
                                non-tensor entries), python/numpy RNG states, module key lists,
                                sha256 + size of every .safetensors file

A checkpoint is built in a hidden temporary directory, fsynced, renamed to ``ckpt_<step>`` and
only then published by atomically rewriting ``latest``; older checkpoints beyond ``keep`` are
deleted last. A crash at any point leaves ``latest`` naming a complete checkpoint.

Loading checks ``state.json`` (strict JSON), each file's size and sha256, parses safetensors and
compares every key and shape with the live modules before touching them; any problem raises one
:class:`CheckpointError` naming the file (and key) involved.

Modules: this one (saving, the checkpoint directories, loading), ``checkpoint_codec`` (file
names, the error, the ``state.json`` value codec), ``checkpoint_rng`` (RNG states),
``checkpoint_validate`` (checks before loading). Import everything from here.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import safetensors.torch
import torch

# the pieces (codec + names, RNG states, validation); their public names are re-exported here
from dreamer_sac.training.checkpoint_codec import (_CKPT_RE, EXTRA_FILE, FORMAT, LATEST_FILE, MODEL_FILE,  # noqa: F401
                                                   OPTIM_FILE, STATE_FILE, TENSOR_FILES, CheckpointError, PathLike,
                                                   _cpu_copy, _decode, _encode, _reject_constant)
from dreamer_sac.training.checkpoint_rng import capture_rng, restore_rng  # noqa: F401
from dreamer_sac.training.checkpoint_validate import _load_modules, _load_optimizers, _read_tensors
from dreamer_sac.utils.atomic import TMP_MARK, atomic_dir, atomic_write_text

def checkpoint_name(step: int) -> str:
    return f"ckpt_{int(step):09d}"


# ---------------------------------------------------------------------------- saving
def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not name or "/" in name:
        raise ValueError(f"{kind} name must be a non-empty string without '/', got {name!r}")


def list_checkpoints(run_dir: PathLike) -> list:
    """``[(step, path), ...]`` of complete-looking checkpoint directories, by increasing step."""
    d = Path(run_dir)
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _CKPT_RE.match(p.name)
        if m and p.is_dir():
            out.append((int(m.group(1)), p))
    return sorted(out)


def save_checkpoint(
    directory: PathLike,
    step: int,
    modules: Mapping[str, torch.nn.Module],
    optimizers: Optional[Mapping[str, torch.optim.Optimizer]] = None,
    extra_tensors: Optional[Mapping[str, torch.Tensor]] = None,
    state: Optional[Mapping[str, Any]] = None,
    keep: int = 2,
    include_rng: bool = True,
) -> Path:
    """Write ``directory/ckpt_<step>/`` atomically, point ``directory/latest`` at it, prune old ones.

    Args:
        modules / optimizers: name -> object (names without '/').
        extra_tensors: name -> tensor, returned as ``load_checkpoint(...)["extra_tensors"]``.
        state: JSON-able dict (config, counters, ...). Tensors, numpy arrays, tuples, int dict
            keys and non-finite floats inside it are also preserved exactly.
        keep: how many checkpoints (by step, up to and including this one) to keep; checkpoints
            with a *higher* step than ``step`` (an abandoned branch) are left alone.
        include_rng: also store python/numpy/torch(/CUDA) global RNG states.

    Returns the path of the new checkpoint directory.
    """
    step = int(step)
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    run_dir = Path(directory)
    run_dir.mkdir(parents=True, exist_ok=True)
    optimizers = optimizers or {}
    extra_tensors = extra_tensors or {}

    model_t: Dict[str, torch.Tensor] = {}
    module_keys: Dict[str, list] = {}
    for name, module in modules.items():
        _check_name("module", name)
        keys = []
        for k, v in module.state_dict().items():
            if not isinstance(v, torch.Tensor):
                raise TypeError(f"module {name!r}: state-dict entry {k!r} is a {type(v).__name__}, not a tensor")
            model_t[f"{name}/{k}"] = _cpu_copy(v)
            keys.append(k)
        module_keys[name] = keys

    optim_t: Dict[str, torch.Tensor] = {}
    optim_json = {}
    for name, opt in optimizers.items():
        _check_name("optimizer", name)
        optim_json[name] = _encode(opt.state_dict(), name, optim_t)

    extra_t: Dict[str, torch.Tensor] = {}
    for name, t in extra_tensors.items():
        _check_name("extra tensor", name)
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"extra tensor {name!r} is a {type(t).__name__}")
        extra_t[f"extra/{name}"] = _cpu_copy(t)
    state_json = _encode(dict(state or {}), "state", extra_t)
    rng_json = _encode(capture_rng(), "rng", extra_t) if include_rng else None

    final = run_dir / checkpoint_name(step)
    with atomic_dir(final) as tmp:
        files = {}
        for fname, tensors in ((MODEL_FILE, model_t), (OPTIM_FILE, optim_t), (EXTRA_FILE, extra_t)):
            data = _serialize(tensors)
            with open(tmp / fname, "wb") as f:
                f.write(data)
            files[fname] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        doc = {
            "format": FORMAT,
            "step": step,
            "time": time.time(),
            "torch_version": torch.__version__,
            "files": files,
            "modules": module_keys,
            "optimizers": optim_json,
            "extra_tensors": sorted(extra_tensors),
            "state": state_json,
            "rng": rng_json,
        }
        (tmp / STATE_FILE).write_text(json.dumps(doc, allow_nan=False) + "\n", encoding="utf-8")
    atomic_write_text(run_dir / LATEST_FILE, final.name + "\n")
    _prune(run_dir, step, keep)
    return final


def _serialize(tensors: Dict[str, torch.Tensor]) -> bytes:
    return safetensors.torch.save(tensors)


def _prune(run_dir: Path, step: int, keep: int) -> None:
    older = [(s, p) for s, p in list_checkpoints(run_dir) if s <= step]
    for _s, p in older[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
    for p in run_dir.iterdir():  # temporaries left by a killed save
        if p.name.startswith(".ckpt_") and TMP_MARK in p.name:
            shutil.rmtree(p, ignore_errors=True)


# ---------------------------------------------------------------------------- loading
def latest_checkpoint(run_dir: PathLike) -> Optional[Path]:
    """The checkpoint ``run_dir/latest`` names (or the highest-step one if there is no pointer);
    None when the run has no checkpoint. Raises CheckpointError for a dangling/corrupt pointer."""
    run_dir = Path(run_dir)
    pointer = run_dir / LATEST_FILE
    if pointer.is_file():
        return _follow_pointer(pointer)
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1][1] if ckpts else None


def _follow_pointer(pointer: Path) -> Path:
    try:
        name = pointer.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(pointer, f"unreadable pointer ({e})") from None
    if not _CKPT_RE.match(name):
        raise CheckpointError(pointer, f"not a checkpoint pointer (content {name[:40]!r})")
    target = pointer.parent / name
    if not (target / STATE_FILE).is_file():
        raise CheckpointError(pointer, f"points to {name}, which is missing or incomplete")
    return target


def resolve_checkpoint(path: PathLike) -> Path:
    """Checkpoint directory for a run dir, a checkpoint dir, its state.json, or a ``latest`` file."""
    p = Path(path)
    if p.is_file():
        if p.name == STATE_FILE:
            return p.parent
        return _follow_pointer(p)
    if p.is_dir():
        if (p / STATE_FILE).is_file():
            return p
        if _CKPT_RE.match(p.name):
            raise CheckpointError(p / STATE_FILE, "missing (incomplete checkpoint)")
        found = latest_checkpoint(p)
        if found is not None:
            return found
        raise CheckpointError(p, "no checkpoint found (no 'latest' pointer and no ckpt_* directory)")
    raise CheckpointError(p, "does not exist")


def load_checkpoint(
    path: PathLike,
    modules: Optional[Mapping[str, torch.nn.Module]] = None,
    optimizers: Optional[Mapping[str, torch.optim.Optimizer]] = None,
    strict: bool = True,
) -> Dict[str, Any]:
    """Load a checkpoint into ``modules``/``optimizers`` (in place) and return its contents.

    Args:
        path: run directory (follows ``latest``), checkpoint directory, or the ``latest`` file.
        strict: refuse a checkpoint holding modules/optimizers that were not passed.

    Returns ``{"step": int, "state": <the saved state dict>, "extra_tensors": {name: Tensor},
    "rng": <RNG states or None>, "path": Path}``; pass it to :func:`restore_rng` to resume the
    random streams. All files and keys are validated before any module is modified; every problem
    raises :class:`CheckpointError` naming the file (and key).
    """
    ckpt = resolve_checkpoint(path)
    state_path = ckpt / STATE_FILE
    try:
        raw = state_path.read_bytes()
    except OSError as e:
        raise CheckpointError(state_path, f"unreadable ({e})") from None
    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
        raise CheckpointError(state_path, f"not a valid JSON checkpoint state ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(state_path, f"not a {FORMAT} state file")
    files = doc.get("files")
    if not isinstance(files, dict):
        raise CheckpointError(state_path, "no file table")
    tensors = {f: _read_tensors(ckpt / f, files.get(f)) for f in TENSOR_FILES}

    _load_modules(ckpt / MODEL_FILE, doc, tensors[MODEL_FILE], modules or {}, strict)
    _load_optimizers(ckpt / OPTIM_FILE, doc, tensors[OPTIM_FILE], optimizers or {}, strict)

    extra_path = str(ckpt / EXTRA_FILE)
    extra = {}
    for name in doc.get("extra_tensors", []):
        key = f"extra/{name}"
        if key not in tensors[EXTRA_FILE]:
            raise CheckpointError(extra_path, f"missing key {key}")
        extra[name] = tensors[EXTRA_FILE][key]
    try:
        user_state = _decode(doc.get("state", {}), tensors[EXTRA_FILE], extra_path)
        rng = _decode(doc.get("rng"), tensors[EXTRA_FILE], extra_path)
    except CheckpointError:
        raise
    except Exception as e:
        raise CheckpointError(state_path, f"malformed state ({e!r})") from None
    try:
        step = int(doc["step"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(state_path, "no valid step") from None
    return {"step": step, "state": user_state, "extra_tensors": extra, "rng": rng, "path": ckpt}
