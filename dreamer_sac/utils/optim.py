"""The two optimisation helpers every learner of the package uses: global-norm gradient clipping
(world model, SAC, DreamerV3 actor-critic, PPO) and Polyak averaging of a target network (SAC's
target critics, DreamerV3's slow critic, the model-free SAC baseline's target encoder)."""

from __future__ import annotations

from typing import Iterable

import torch
from torch import nn

__all__ = ["clip_grad_norm", "polyak_update"]


def clip_grad_norm(params: Iterable[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Global L2 norm of the gradients of ``params`` *before* clipping (0-dim tensor, no host sync).

    ``max_norm > 0`` rescales the gradients to at most that norm (``torch.nn.utils.clip_grad_norm_``);
    ``max_norm <= 0`` only measures (``get_total_norm``, the norm ``clip_grad_norm_`` computes).
    Parameters without a gradient are skipped; with none at all the norm is 0.
    """
    params = list(params)
    if max_norm > 0:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros((), device=params[0].device if params else None)
    return torch.nn.utils.get_total_norm(grads)


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``theta_bar <- theta_bar + tau (theta - theta_bar)`` for every parameter of ``target``
    (one fused ``_foreach_lerp_``); buffers (if any) are copied. The two modules must have the
    same structure (``target`` is a deep copy of ``source``)."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
    for bt, bs in zip(target.buffers(), source.buffers()):
        bt.copy_(bs)
