"""Cheap non-finite guards for losses and gradients (one host sync on the success path)."""

from __future__ import annotations

import math
from typing import Mapping, Optional, Union

import torch

Number = Union[torch.Tensor, float, int]


class NonFiniteError(RuntimeError):
    """A loss or gradient norm is NaN/inf. ``name`` is the offending entry, ``what`` its kind."""

    def __init__(self, name: str, what: str = "loss", value: Optional[float] = None) -> None:
        self.name = name
        self.what = what
        self.value = value
        super().__init__(f"non-finite {what} {name!r}" + ("" if value is None else f" (value {value})"))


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

