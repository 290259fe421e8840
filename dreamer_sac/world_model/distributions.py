"""Pure distribution helpers of the world model.

Following DreamerV3 (Hafner et al., 2023, "Mastering Diverse Domains through World Models",
arXiv:2301.04104): symlog/symexp squashing, two-hot targets over symlog-spaced bins, 32x32
categorical latents with a 1 % uniform mix and straight-through gradients, and the KL terms
used by the balanced KL loss. The diagonal-Gaussian latent (ablation A8) follows DreamerV1/V2.

Shapes: categorical logits are ``(..., stoch, classes)``; samples returned to the RSSM are
flattened to ``(..., stoch * classes)`` by the caller. Gaussian statistics are ``(..., D)``.
"""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F

__all__ = [
    "symlog",
    "symexp",
    "make_bins",
    "twohot_encode",
    "twohot_decode",
    "twohot_encode_value",
    "twohot_targets",
    "bin_values",
    "twohot_mean",
    "twohot_cross_entropy",
    "DiscreteLatent",
    "GaussianLatent",
]


# ---------------------------------------------------------------------------------------------
# symlog / two-hot (DreamerV3 Sec. "Robust predictions")
# ---------------------------------------------------------------------------------------------
def symlog(x: torch.Tensor) -> torch.Tensor:
    """symlog(x) = sign(x) * ln(1 + |x|)  (DreamerV3, Hafner et al. 2023, Eq. 9)."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`symlog`: sign(x) * (exp(|x|) - 1)  (DreamerV3, Hafner et al. 2023)."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def make_bins(num: int, low: float, high: float, device=None, dtype=torch.float32) -> torch.Tensor:
    """``num`` equally spaced bin centres in symlog space (DreamerV3 uses 255 bins in [-20, 20]).

    When ``low == -high`` the bins are made exactly antisymmetric (``linspace`` alone is off by
    float rounding), so a uniform two-hot distribution decodes to exactly 0."""
    bins = torch.linspace(low, high, num, device=device, dtype=dtype)
    if low == -high:
        bins = 0.5 * (bins - bins.flip(0))
    return bins


def _interpolate_twohot(x: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Weights over the increasing ``grid`` that put ``x`` (clamped to the grid) between its two
    nearest points, linearly, so that ``sum(w * grid) == x``; shape ``x.shape + (len(grid),)``."""
    K = grid.shape[0]
    x = x.to(grid.dtype).clamp(grid[0], grid[-1])
    below = (torch.searchsorted(grid, x.contiguous(), right=True) - 1).clamp(0, K - 2)
    above = below + 1
    g_lo, g_hi = grid[below], grid[above]
    w_hi = ((x - g_lo) / (g_hi - g_lo)).clamp(0.0, 1.0)
    out = torch.zeros(*x.shape, K, device=x.device, dtype=grid.dtype)
    out.scatter_(-1, below.unsqueeze(-1), (1.0 - w_hi).unsqueeze(-1))
    out.scatter_add_(-1, above.unsqueeze(-1), w_hi.unsqueeze(-1))
    return out


def bin_values(bins: torch.Tensor) -> torch.Tensor:
    """``symexp(bins)`` in float32: the value of each bin. ``symexp`` is exactly odd in floating
    point (sign times a function of |x|), so the exactly antisymmetric bins of :func:`make_bins`
    give exactly antisymmetric values; no check (and no host sync) is needed here."""
    return symexp(bins.to(torch.float32))


def twohot_encode_value(x: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Two-hot weights of the raw value ``x`` interpolated in *value* space between the bins'
    values ``symexp(b_i)``: ``sum(w * symexp(bins)) == x`` exactly (within the bin range).

    The target of ``twohot_cross_entropy(..., mode="expected")``: the cross-entropy optimum is
    ``p = E[w(x)]``, so the decode ``sum_i p_i symexp(b_i) = E[x]`` is the unbiased mean of any
    target distribution -- a point target and a crash/no-crash mixture alike (issue 12).
    """
    return _interpolate_twohot(x, bin_values(bins))


def twohot_encode(x: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Two-hot weights of ``x`` over ``bins`` (DreamerV3, Hafner et al. 2023, Eq. 10).

    ``x`` is already in the bins' space (i.e. pass ``symlog(r)``); values outside the bin range
    are clamped to the edge bins. Returns ``x.shape + (len(bins),)``, rows summing to one, with
    the weight split linearly between the two nearest bins so that ``sum(w * bins) == x``.
    """
    return _interpolate_twohot(x, bins)


def twohot_mean(logits: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Expected value in symlog space, ``sum(softmax(logits) * bins)``."""
    return (torch.softmax(logits, dim=-1) * bins).sum(-1)


def twohot_decode(logits: torch.Tensor, bins: torch.Tensor, mode: str = "expected") -> torch.Tensor:
    """Prediction of a two-hot head over symlog-spaced ``bins``.

    ``mode="expected"`` (default): the expectation in value space, ``sum_i p_i * symexp(b_i)``
    -- the mean of the predicted mixture, as the current DreamerV3 code decodes. Unbiased for a
    mixture: with P(crash) = 0.1 at R = -40 and 0.9 at R = 0 it returns -4.0.

    ``mode="symexp_mean"``: ``symexp(sum_i p_i * b_i)``, the transform of the symlog-space mean
    (the first DreamerV3 paper's formula; this package's decode until issue 12). It shrinks a
    mixture towards its larger mode: the example above decodes to symexp(0.1 * symlog(-40))
    = -0.45, so rare large penalties (crashes) are under-priced ~10x.

    The sum always runs pairwise from the outside in (bins ``i`` and ``K-1-i`` first; for any bins
    the same sum in another order), so over the exactly antisymmetric bins of :func:`make_bins` a
    uniform distribution (a zero-initialised head) decodes to exactly 0 despite values up to
    symexp(20) ~ 5e8 at the edges. No data-dependent branch: no host sync on the hot path.
    Computed in float32 whatever the logits' dtype.
    """
    probs = torch.softmax(logits.float(), dim=-1)
    bins = bins.to(probs.device, torch.float32)
    if mode == "symexp_mean":
        return symexp((probs * bins).sum(-1))
    _check_mode(mode)
    values = bin_values(bins)
    K = bins.shape[0]
    m = K // 2
    lo = (probs[..., :m] * values[:m]).flip(-1)
    hi = probs[..., K - m:] * values[K - m:]
    out = (lo + hi).sum(-1)
    if K % 2:
        out = out + probs[..., m] * values[m]
    return out


def _check_mode(mode: str) -> None:
    if mode not in ("expected", "symexp_mean"):
        raise ValueError(f"two-hot mode={mode!r}: allowed values are 'expected', 'symexp_mean'")


def twohot_targets(target: torch.Tensor, bins: torch.Tensor, mode: str = "expected") -> torch.Tensor:
    """Two-hot weights of a raw target under a decode ``mode``: interpolated in value space for
    ``"expected"`` (:func:`twohot_encode_value`), in symlog space for ``"symexp_mean"``
    (``twohot_encode(symlog(target))``, DreamerV3's original encoding). Each pairs with the decode
    of the same name so that a point target decodes back to itself."""
    if mode == "symexp_mean":
        return twohot_encode(symlog(target), bins)
    _check_mode(mode)
    return twohot_encode_value(target, bins)


def twohot_cross_entropy(logits: torch.Tensor, target: torch.Tensor, bins: torch.Tensor,
                         mode: str = "expected") -> torch.Tensor:
    """Cross-entropy of the head's logits against :func:`twohot_targets` of the raw ``target``;
    shape ``target.shape``. Computed in float32."""
    weights = twohot_targets(target.float(), bins.float(), mode)
    return -(weights * torch.log_softmax(logits.float(), dim=-1)).sum(-1)


# ---------------------------------------------------------------------------------------------
# Categorical latent (DreamerV2/V3)
# ---------------------------------------------------------------------------------------------
class DiscreteLatent:
    """``stoch`` independent categoricals with ``classes`` classes each (DreamerV3: 32 x 32).

    ``probs = (1 - unimix) * softmax(logits) + unimix / classes`` (DreamerV3's 1 % unimix keeps
    every probability >= unimix / classes, so the KL never explodes). Samples are one-hot with a
    straight-through gradient ``sample + probs - sg(probs)`` (Bengio et al. 2013; DreamerV2).
    """

    def __init__(self, stoch: int, classes: int, unimix: float = 0.01):
        self.stoch, self.classes, self.unimix = int(stoch), int(classes), float(unimix)

    @property
    def stats_dim(self) -> int:
        return self.stoch * self.classes

    def reshape_logits(self, raw: torch.Tensor) -> torch.Tensor:
        """(..., stoch*classes) network output -> (..., stoch, classes) logits."""
        return raw.reshape(*raw.shape[:-1], self.stoch, self.classes)

    def probs(self, logits: torch.Tensor) -> torch.Tensor:
        p = torch.softmax(logits, dim=-1)
        if self.unimix > 0.0:
            p = (1.0 - self.unimix) * p + self.unimix / self.classes
        return p

    def log_probs(self, logits: torch.Tensor) -> torch.Tensor:
        if self.unimix > 0.0:
            return torch.log(self.probs(logits))
        return torch.log_softmax(logits, dim=-1)

    def sample(self, logits: torch.Tensor) -> torch.Tensor:
        """One-hot sample (Gumbel-max) with straight-through gradient; shape of ``logits``."""
        probs = self.probs(logits)
        with torch.no_grad():  # the draw itself needs no graph: only ``probs`` carries the gradient
            u = torch.rand_like(probs).clamp_(1e-20, 1.0 - 1e-7)
            idx = torch.argmax(torch.log(probs) - torch.log(-torch.log(u)), dim=-1)
            onehot = F.one_hot(idx, self.classes).to(probs.dtype)
        return onehot + probs - probs.detach()

    def mode(self, logits: torch.Tensor) -> torch.Tensor:
        """One-hot argmax with straight-through gradient."""
        probs = self.probs(logits)
        onehot = F.one_hot(torch.argmax(logits, dim=-1), self.classes).to(probs.dtype)
        return onehot + probs - probs.detach()

    def kl(self, lhs_logits: torch.Tensor, rhs_logits: torch.Tensor) -> torch.Tensor:
        """KL(lhs || rhs) summed over the ``stoch`` variables; shape ``logits.shape[:-2]``."""
        lp, rp = self.log_probs(lhs_logits), self.log_probs(rhs_logits)
        return (lp.exp() * (lp - rp)).sum((-2, -1))

    def kl_balanced(self, post_logits: torch.Tensor, prior_logits: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(KL(sg(post) || prior), KL(post || sg(prior)))`` (DreamerV3's dynamics and
        representation terms) from one evaluation of each side's log-probabilities: the same
        values and gradients as two :meth:`kl` calls on detached logits."""
        lp, rp = self.log_probs(post_logits), self.log_probs(prior_logits)
        lp_sg, rp_sg = lp.detach(), rp.detach()
        dyn = (lp_sg.exp() * (lp_sg - rp)).sum((-2, -1))
        rep = (lp.exp() * (lp - rp_sg)).sum((-2, -1))
        return dyn, rep

    def entropy(self, logits: torch.Tensor) -> torch.Tensor:
        lp = self.log_probs(logits)
        return -(lp.exp() * lp).sum((-2, -1))


# ---------------------------------------------------------------------------------------------
# Diagonal Gaussian latent (ablation A8)
# ---------------------------------------------------------------------------------------------
class GaussianLatent:
    """Diagonal Gaussian of ``dim`` dims: ``std = softplus(raw_std) + min_std``, reparameterised
    samples. Used for the continuous-latent ablation (DreamerV1; compared in DreamerV2/V3)."""

    def __init__(self, dim: int, min_std: float = 0.1):
        self.dim, self.min_std = int(dim), float(min_std)

    @property
    def stats_dim(self) -> int:
        return 2 * self.dim

    def params(self, raw: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """(..., 2*dim) network output -> mean (..., dim), std (..., dim)."""
        mean, raw_std = raw.chunk(2, dim=-1)
        return mean, F.softplus(raw_std) + self.min_std

    @staticmethod
    def sample(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        return mean + std * torch.randn_like(std)

    @staticmethod
    def mode(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        return mean

    @staticmethod
    def kl(mean1: torch.Tensor, std1: torch.Tensor, mean2: torch.Tensor, std2: torch.Tensor) -> torch.Tensor:
        """KL(N(mean1, std1) || N(mean2, std2)) summed over the last dim."""
        var_ratio = (std1 / std2).pow(2)
        t = ((mean1 - mean2) / std2).pow(2)
        return 0.5 * (var_ratio + t - 1.0 - torch.log(var_ratio)).sum(-1)

    @staticmethod
    def entropy(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        return (0.5 * (1.0 + torch.log(2.0 * torch.pi * std.pow(2)))).sum(-1)
