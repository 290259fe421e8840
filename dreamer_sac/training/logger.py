"""Metrics logger: one JSON line per ``log`` call in ``run_dir/metrics.jsonl`` + TensorBoard scalars.

Line format (strict JSON, one object per line, flushed after every line)::

    {"step": 12000, "time": 1765612345.12, "train/loss_model": 1.83, "train/alpha": 0.1, ...}

Keys are ``"<prefix>/<metric>"`` (prefixes used by the trainer: ``train``, ``eval``, ``report``);
non-finite values are written as ``null``. TensorBoard receives the same names as scalars under
``run_dir/tb`` (NaN/inf are passed through; TensorBoard shows them as gaps/outliers).

Resume: ``Logger(run_dir, resume_step=N)`` keeps only the lines with ``step <= N`` (atomic rewrite)
and asks TensorBoard to purge events with a step > N, so a run resumed from the checkpoint of
step N has neither duplicate nor missing steps once it logs again from step N + 1. A half-written
last line (a crash mid-write) is always dropped.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import torch

from dreamer_sac.utils.atomic import atomic_write_text
from dreamer_sac.utils.rundir import RunDir

PathLike = Union[str, os.PathLike]


def _scan(text: str, where: str, strict: bool) -> List[Tuple[str, dict]]:
    """(raw line, record) pairs; an unterminated or unparsable final line is dropped."""
    lines = text.split("\n")
    complete = lines[:-1]  # the piece after the last "\n" is either "" or a half-written line
    out = []
    for i, line in enumerate(complete):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or not isinstance(rec.get("step"), int):
                raise ValueError("not a record with an integer 'step'")
        except ValueError as e:
            if i == len(complete) - 1 and lines[-1] == "":
                # last terminated line is unparsable: treat as a torn write too
                warnings.warn(f"{where}: dropping unparsable last line {i + 1}")
                continue
            if strict:
                raise ValueError(f"{where}: line {i + 1} is not valid JSON ({e})") from None
            warnings.warn(f"{where}: skipping corrupt line {i + 1} ({e})")
            continue
        out.append((line, rec))
    return out


def read_metrics(path: PathLike, strict: bool = True) -> List[dict]:
    """Records of a metrics file (or of ``<run_dir>/metrics.jsonl``), skipping a half-written last
    line. A corrupt line in the middle raises ValueError (``strict``) or is skipped with a warning."""
    p = Path(path)
    if p.is_dir():
        p = RunDir(p).metrics
    text = p.read_text(encoding="utf-8", errors="replace")
    return [rec for _line, rec in _scan(text, str(p), strict)]


def _to_python(metrics: Mapping[str, Any]) -> Dict[str, Any]:
    """Plain numbers; all tensor values are fetched with a single host transfer per device."""
    out: Dict[str, Any] = {}
    tensors: Dict[torch.device, List[Tuple[str, torch.Tensor]]] = {}
    for k, v in metrics.items():
        if not isinstance(k, str):
            raise TypeError(f"metric names must be strings, got {k!r}")
        if isinstance(v, torch.Tensor):
            if v.numel() != 1:
                raise ValueError(f"metric {k!r} is a tensor with {v.numel()} elements, expected a scalar")
            tensors.setdefault(v.device, []).append((k, v.detach().reshape(()).double()))
            out[k] = None  # placeholder keeps the caller's order
        elif isinstance(v, bool):
            out[k] = int(v)
        elif isinstance(v, int):
            out[k] = v
        elif hasattr(v, "__float__"):  # float, numpy scalars
            out[k] = float(v)
        else:
            raise TypeError(f"metric {k!r} has non-numeric value {v!r}")
    for items in tensors.values():
        values = torch.stack([t for _k, t in items]).cpu().tolist()
        for (k, _t), val in zip(items, values):
            out[k] = val
    return out


class Logger:
    """JSONL + TensorBoard metrics logger for one run directory.

    Args:
        run_dir: created if needed; metrics go to ``run_dir/metrics.jsonl``.
        use_tensorboard: also write TensorBoard event files to ``tb_dir`` (default ``run_dir/tb``).
        resume_step: when resuming from a checkpoint of this step, drop logged lines with a larger
            step (and purge those TensorBoard events). None: append to the existing file as is.
    """

    def __init__(
        self,
        run_dir: PathLike,
        use_tensorboard: bool = True,
        resume_step: Optional[int] = None,
        tb_dir: Optional[PathLike] = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = RunDir(self.run_dir).metrics
        self.resume_step = None if resume_step is None else int(resume_step)
        if self.path.exists():
            self._repair()
        self._file = open(self.path, "a", encoding="utf-8")
        self._tb = None
        if use_tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            kwargs = {} if self.resume_step is None else {"purge_step": self.resume_step + 1}
            self._tb = SummaryWriter(log_dir=str(tb_dir or RunDir(self.run_dir).tensorboard), **kwargs)

    def _repair(self) -> None:
        """Drop a torn last line and, when resuming, every line past ``resume_step`` (atomic rewrite)."""
        text = self.path.read_text(encoding="utf-8", errors="replace")
        entries = _scan(text, str(self.path), strict=False)
        if self.resume_step is not None:
            entries = [(line, rec) for line, rec in entries if rec["step"] <= self.resume_step]
        new_text = "".join(line + "\n" for line, _rec in entries)
        if new_text != text:
            atomic_write_text(self.path, new_text)

    def log(self, step: int, metrics: Mapping[str, Any], prefix: str = "train") -> dict:
        """Append one line ``{"step", "time", "<prefix>/<key>": value, ...}``; returns the record."""
        if self._file is None:
            raise RuntimeError("Logger is closed")
        values = _to_python(metrics)
        record: Dict[str, Any] = {"step": int(step), "time": time.time()}
        for k, v in values.items():
            name = f"{prefix}/{k}" if prefix else k
            if name in ("step", "time"):
                raise ValueError(f"metric name {name!r} is reserved")
            record[name] = v if (v is None or math.isfinite(v)) else None
        self._file.write(json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()
        if self._tb is not None:
            for k, v in values.items():
                name = f"{prefix}/{k}" if prefix else k
                self._tb.add_scalar(name, float("nan") if v is None else v, global_step=int(step), walltime=record["time"])
        return record

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> "Logger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
