"""Cheap non-finite guards for losses and gradients (one host sync on the success path)."""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Optional, Union

import torch

Number = Union[torch.Tensor, float, int]


class NonFiniteError(RuntimeError):
    """A loss or gradient norm is NaN/inf. ``name`` is the offending entry, ``what`` its kind."""

    def __init__(self, name: str, what: str = "loss", value: Optional[float] = None) -> None:
        self.name = name
        self.what = what
        self.value = value
        super().__init__(f"non-finite {what} {name!r}" + ("" if value is None else f" (value {value})"))


def _is_finite_host(v: torch.Tensor) -> bool:
    return bool(torch.isfinite(v.detach()).all().item())


def check_finite(losses: Mapping[str, Number], what: str = "loss") -> None:
    """Raise :class:`NonFiniteError` naming the first non-finite entry of ``losses``.

    Tensor entries (any shape) are reduced on their device and stacked, so the success path costs
    one device->host sync per device involved (normally one). Names are searched only on failure.
    """
    by_device = {}
    for name, v in losses.items():
        if isinstance(v, torch.Tensor):
            by_device.setdefault(v.device, []).append((name, v))
        elif not math.isfinite(float(v)):
            raise NonFiniteError(name, what, float(v))
    for items in by_device.values():
        flags = torch.stack([torch.isfinite(v.detach()).all() for _n, v in items])
        if bool(flags.all().item()):
            continue
        bad = flags.cpu().tolist()
        for (name, v), ok in zip(items, bad):
            if not ok:
                value = float(v.detach().float().reshape(-1)[~torch.isfinite(v.detach().reshape(-1))][0].item()) if v.numel() else None
                raise NonFiniteError(name, what, value)


def grad_norm_or_raise(
    parameters: Union[torch.Tensor, Iterable[torch.Tensor]],
    max_norm: Optional[float],
    name: str,
    norm_type: float = 2.0,
) -> torch.Tensor:
    """Clip gradients to ``max_norm`` (None/inf: measure only) and return the pre-clip total norm.

    Raises :class:`NonFiniteError` (``what="gradient norm"``) naming ``name`` when the norm is NaN/inf
    (one device sync). Gradients may already have been scaled by a NaN factor then: skip the
    optimiser step. Parameters without ``.grad`` are ignored; none at all gives a norm of 0.
    """
    params = [parameters] if isinstance(parameters, torch.Tensor) else list(parameters)
    limit = float("inf") if max_norm is None else float(max_norm)
    norm = torch.nn.utils.clip_grad_norm_(params, limit, norm_type=norm_type, error_if_nonfinite=False)
    if not _is_finite_host(norm):
        raise NonFiniteError(name, "gradient norm", float(norm.item()))
    return norm
