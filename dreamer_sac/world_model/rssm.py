"""Recurrent State-Space Model (paper Sec. 3.2, Eq. 2; DreamerV3, Hafner et al. 2023).

    x_t      = SiLU(LN(W_in [z_{t-1}, a_{t-1}]))                  (input layer)
    h_t      = LNGRU(x_t, h_{t-1})                                 deterministic state, `deter`
    prior    p(z_t | h_t)      = Linear(SiLU(LN(W_p h_t)))         logits (or mean/std)
    posterior q(z_t | h_t, e_t) = Linear(SiLU(LN(W_q [h_t, e_t])))  logits (or mean/std)
    feature  = concat(h_t, flatten(z_t))                           256 + 32*32 = 1280

``is_first`` resets the *previous* state to the initial state and zeroes the previous action
before the step (DreamerV3's convention), so the first posterior of an episode is
``q(z_0 | f(h_init, z_init, 0), e_0)``.

Unroll cost: the linear maps of the embedding (inside q) and of the previous action (inside the
input layer) do not depend on the recurrence, so :meth:`RSSM.observe` applies them to all B*T
rows at once (splitting the concat-Linear's weight by columns, which is exactly the same map);
the prior is a function of h_t only and is also evaluated after the loop for all rows at once.
Only the z-part of the input layer, the GRU and the rest of the posterior run per step.

Uncertainty heads (off by default; docs/adaptive_horizon.md), all functions of a detached h_t:

    extra priors  p_i(z_t | h_t) = PriorEnsemble_i(sg(h_t)),  i = 1..K   (world_model.prior_heads = K)
    KL head       g(h_t) ~ symlog KL(q(z_t | h_t, e_t) || p(z_t | h_t))  (world_model.kl_head)
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import WorldModelConfig
from .distributions import DiscreteLatent, GaussianLatent, symexp
from .networks import MLP, LayerNorm

__all__ = ["RSSMState", "LayerNormGRUCell", "PriorEnsemble", "RSSM", "mean_pairwise_jsd", "UNCERTAINTY_SIGNALS"]

# the uncertainty signals :meth:`RSSM.uncertainty` computes from a deterministic state
UNCERTAINTY_SIGNALS = ("entropy", "disagreement", "kl_head")

# number of trailing (non-batch) dims of each state field
_TRAILING = {"deter": 1, "stoch": 1, "logits": 2, "mean": 1, "std": 1}


@dataclass
class RSSMState:
    """Latent state with arbitrary leading batch dims ``batch_shape``.

    ``deter`` (..., deter); ``stoch`` (..., stoch*classes) flattened sample (one-hot with
    straight-through gradient for the discrete latent); ``logits`` (..., stoch, classes) raw
    logits (discrete, unimix is applied by :class:`DiscreteLatent`), or ``mean``/``std``
    (..., stoch*classes) (Gaussian).
    """

    deter: torch.Tensor
    stoch: torch.Tensor
    logits: Optional[torch.Tensor] = None
    mean: Optional[torch.Tensor] = None
    std: Optional[torch.Tensor] = None

    # --- generic helpers -------------------------------------------------------------------------
    def as_dict(self) -> Dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}

    def _apply(self, fn: Callable[[str, torch.Tensor], torch.Tensor]) -> "RSSMState":
        return RSSMState(**{k: fn(k, v) for k, v in self.as_dict().items()})

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> "RSSMState":
        """Apply ``fn`` to every tensor (``fn`` must keep the trailing dims)."""
        return self._apply(lambda k, v: fn(v))

    @property
    def batch_shape(self) -> Tuple[int, ...]:
        return tuple(self.deter.shape[:-1])

    @property
    def device(self) -> torch.device:
        return self.deter.device

    def detach(self) -> "RSSMState":
        return self.map(torch.Tensor.detach)

    def to(self, *args, **kwargs) -> "RSSMState":
        return self.map(lambda v: v.to(*args, **kwargs))

    def reshape_batch(self, *shape: int) -> "RSSMState":
        """Reshape the leading batch dims, e.g. ``(B, T) -> (B*T,)`` with ``reshape_batch(-1)``."""
        return self._apply(lambda k, v: v.reshape(*shape, *v.shape[v.dim() - _TRAILING[k]:]))

    def flatten(self) -> "RSSMState":
        """Merge all batch dims into one: (B, T, ...) -> (B*T, ...)."""
        return self.reshape_batch(-1)

    def __getitem__(self, idx) -> "RSSMState":
        """Index the leading batch dims, e.g. ``state[:, t]``."""
        return self.map(lambda v: v[idx])

    def where(self, mask: torch.Tensor, other: "RSSMState") -> "RSSMState":
        """``other`` where ``mask`` (bool, shape batch_shape) is True, else ``self``."""
        o = other.as_dict()
        return self._apply(lambda k, v: torch.where(mask.reshape(*mask.shape, *([1] * _TRAILING[k])), o[k], v))

    @staticmethod
    def stack(states: Sequence["RSSMState"], dim: int = 1) -> "RSSMState":
        keys = states[0].as_dict().keys()
        return RSSMState(**{k: torch.stack([getattr(s, k) for s in states], dim) for k in keys})

    @staticmethod
    def cat(states: Sequence["RSSMState"], dim: int = 0) -> "RSSMState":
        keys = states[0].as_dict().keys()
        return RSSMState(**{k: torch.cat([getattr(s, k) for s in states], dim) for k in keys})


class LayerNormGRUCell(nn.Module):
    """GRU with one bias-free Linear over concat(x, h) -> (reset, cand, update), LayerNorm over
    the 3*size outputs, and update-gate bias -1 (DreamerV2/V3)::

        r, c, u = split(LN(W [x, h]));  r = sigmoid(r);  c = tanh(r * c);  u = sigmoid(u - 1)
        h' = u * c + (1 - u) * h
    """

    def __init__(self, input_size: int, size: int, update_bias: float = -1.0):
        super().__init__()
        self.size, self.update_bias = size, update_bias
        self.linear = nn.Linear(input_size + size, 3 * size, bias=False)
        self.norm = LayerNorm(3 * size)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = self.norm(self.linear(torch.cat([x, h], -1)))
        reset, cand, update = parts.chunk(3, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update + self.update_bias)
        return update * cand + (1.0 - update) * h


def mean_pairwise_jsd(probs: torch.Tensor) -> torch.Tensor:
    """Mean over the K(K-1)/2 pairs i < j of the Jensen-Shannon divergence between K factorised
    categoricals, each summed over its ``stoch`` variables (nats)::

        JSD(P, Q) = 1/2 KL(P || M) + 1/2 KL(Q || M) = H(M) - (H(P) + H(Q)) / 2,   M = (P + Q) / 2

    (the entropy form: each head's entropy once, one log per pair). ``probs``: (..., K, stoch,
    classes) with K >= 2 -> (...). A zero probability contributes 0 (0 log 0 = 0)."""
    K = probs.shape[-3]
    if K < 2:
        raise ValueError(f"mean_pairwise_jsd needs K >= 2 distributions, got {K}")
    tiny = torch.finfo(probs.dtype).tiny

    def entropy(p: torch.Tensor) -> torch.Tensor:
        return -(p * p.clamp_min(tiny).log()).sum((-2, -1))

    i, j = torch.triu_indices(K, K, 1, device=probs.device)
    h = entropy(probs)  # (..., K)
    h_mix = entropy(0.5 * (probs[..., i, :, :] + probs[..., j, :, :]))  # (..., pairs)
    return (h_mix - 0.5 * (h[..., i] + h[..., j])).mean(-1)


class PriorEnsemble(nn.Module):
    """K prior heads over one input, each the prior's shape Linear(no bias)-LayerNorm-SiLU-Linear,
    evaluated together: the K first layers are one Linear to K*units (the same maps, one matmul),
    the K output layers one batched product. (..., in_dim) -> (..., K, out_dim), float32."""

    def __init__(self, heads: int, in_dim: int, units: int, out_dim: int):
        super().__init__()
        self.heads, self.units, self.out_dim = int(heads), int(units), int(out_dim)
        self.inp = nn.Linear(in_dim, heads * units, bias=False)  # nn.Linear's init: fan_in = in_dim per head
        self.norm_weight = nn.Parameter(torch.ones(heads, units))
        self.norm_bias = nn.Parameter(torch.zeros(heads, units))
        bound = 1.0 / units ** 0.5  # nn.Linear(units, out_dim)'s default bound, per head
        self.out_weight = nn.Parameter(torch.empty(heads, units, out_dim).uniform_(-bound, bound))
        self.out_bias = nn.Parameter(torch.empty(heads, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x).float().reshape(*x.shape[:-1], self.heads, self.units)
        h = F.silu(F.layer_norm(h, (self.units,)) * self.norm_weight + self.norm_bias)  # float32 statistics
        y = torch.einsum("...ku,kuo->...ko", h, self.out_weight) + self.out_bias
        return y if y.dtype == torch.float32 else y.float()


class RSSM(nn.Module):
    def __init__(self, cfg: WorldModelConfig, embed_dim: int, action_dim: int):
        super().__init__()
        self.cfg = cfg
        self.embed_dim, self.action_dim = int(embed_dim), int(action_dim)
        self.deter_dim, self.stoch_dim = cfg.deter, cfg.stoch_dim
        self.discrete = cfg.latent == "discrete"
        self.dist: Union[DiscreteLatent, GaussianLatent]
        if self.discrete:
            self.dist = DiscreteLatent(cfg.stoch, cfg.classes, cfg.unimix)
        else:
            self.dist = GaussianLatent(cfg.stoch_dim, cfg.min_std)
        stats = self.dist.stats_dim
        H = cfg.hidden
        # input layer over concat(z_{t-1}, a_{t-1}); its weight is used column-split in observe()
        self.img_in = nn.Linear(self.stoch_dim + self.action_dim, H, bias=False)
        self.img_in_norm = LayerNorm(H)
        self.gru = LayerNormGRUCell(H, cfg.deter)
        self.prior_net = MLP(cfg.deter, stats, H, 1)
        # posterior over concat(h_t, e_t); the e-columns are applied to all steps at once
        self.post_in = nn.Linear(cfg.deter + self.embed_dim, H, bias=False)
        self.post_norm = LayerNorm(H)
        self.post_out = nn.Linear(H, stats)
        self.learned_init = cfg.initial_state == "learned"
        if self.learned_init:
            self.init_deter = nn.Parameter(torch.zeros(cfg.deter))
        # uncertainty heads: built under a forked RNG, so enabling them leaves every other
        # module's initialisation (and the draws after it) as without them
        self.prior_ensemble: Optional[PriorEnsemble] = None
        self.kl_head: Optional[MLP] = None
        with torch.random.fork_rng(devices=[]):
            if cfg.prior_heads > 0:
                self.prior_ensemble = PriorEnsemble(cfg.prior_heads, cfg.deter, cfg.prior_head_units or H, stats)
            if cfg.kl_head:
                self.kl_head = MLP(cfg.deter, 1, H, 1)

    # --- state construction ------------------------------------------------------------------------
    @property
    def feature_dim(self) -> int:
        return self.deter_dim + self.stoch_dim

    def _param_like(self) -> torch.Tensor:
        return self.post_out.weight

    def _stats(self, raw: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Raw network output (..., stats_dim) -> {'logits'} or {'mean', 'std'} (float32 even
        when the network ran under bf16 autocast: sampling, KL and entropy math stay float32)."""
        if raw.dtype != torch.float32:
            raw = raw.float()
        if self.discrete:
            return {"logits": self.dist.reshape_logits(raw)}
        mean, std = self.dist.params(raw)
        return {"mean": mean, "std": std}

    def _draw(self, stats: Dict[str, torch.Tensor], sample: bool) -> torch.Tensor:
        """Flattened z from the statistics: a sample (straight-through / reparameterised) or the mode."""
        if self.discrete:
            logits = stats["logits"]
            z = self.dist.sample(logits) if sample else self.dist.mode(logits)
            return z.reshape(*z.shape[:-2], self.stoch_dim)
        return self.dist.sample(stats["mean"], stats["std"]) if sample else stats["mean"]

    def _make_state(self, deter: torch.Tensor, raw: torch.Tensor, sample: bool) -> RSSMState:
        """Build a state from h and the raw network output (..., stats_dim)."""
        stats = self._stats(raw)
        return RSSMState(deter=deter, stoch=self._draw(stats, sample), **stats)

    def initial_state(self, batch_size: Union[int, Sequence[int]]) -> RSSMState:
        """Initial state with batch shape ``batch_size`` (int or tuple).

        learned: deter = tanh(param), stoch = mode of the prior p(z | deter); zero: all zeros
        (uniform logits / unit std). Lives on the module's device and dtype.
        """
        shape = (batch_size,) if isinstance(batch_size, int) else tuple(batch_size)
        ref = self._param_like()
        if self.learned_init:
            deter = torch.tanh(self.init_deter)
            state = self._make_state(deter, self.prior_net(deter), sample=False)
            return state.map(lambda v: v.expand(*shape, *v.shape))
        deter = ref.new_zeros(*shape, self.deter_dim)
        stoch = ref.new_zeros(*shape, self.stoch_dim)
        if self.discrete:
            return RSSMState(deter, stoch, logits=ref.new_zeros(*shape, self.cfg.stoch, self.cfg.classes))
        return RSSMState(deter, stoch, mean=ref.new_zeros(*shape, self.stoch_dim), std=ref.new_ones(*shape, self.stoch_dim))

    def feature(self, state: RSSMState) -> torch.Tensor:
        return torch.cat([state.deter, state.stoch], -1)

    # --- single steps --------------------------------------------------------------------------
    def _split_weights(self):
        S, D = self.stoch_dim, self.deter_dim
        w_in, w_post = self.img_in.weight, self.post_in.weight
        return w_in[:, :S], w_in[:, S:], w_post[:, :D], w_post[:, D:]

    def _recur(self, state: RSSMState, a_proj: torch.Tensor, w_z: torch.Tensor) -> torch.Tensor:
        x = F.silu(self.img_in_norm(F.linear(state.stoch, w_z) + a_proj))
        return self.gru(x, state.deter)

    def _posterior_raw(self, deter: torch.Tensor, e_proj: torch.Tensor, w_h: torch.Tensor) -> torch.Tensor:
        return self.post_out(F.silu(self.post_norm(F.linear(deter, w_h) + e_proj)))

    def img_step(self, state: RSSMState, action: torch.Tensor, sample: bool = True) -> RSSMState:
        """Prior step: h' = f(h, z, a), z' ~ p(z' | h'). Any leading batch shape."""
        w_z, w_a, _, _ = self._split_weights()
        deter = self._recur(state, F.linear(action, w_a), w_z)
        return self._make_state(deter, self.prior_net(deter), sample)

    def prior(self, deter: torch.Tensor, sample: bool = True) -> RSSMState:
        return self._make_state(deter, self.prior_net(deter), sample)

    def obs_step(self, state: RSSMState, prev_action: torch.Tensor, embed: torch.Tensor,
                 is_first: torch.Tensor, sample: bool = True) -> RSSMState:
        """Posterior step for a batch (N,): resets where ``is_first``, then q(z | h, e)."""
        first = is_first.to(device=embed.device).bool().reshape(-1)
        if bool(first.any()):  # (acting reads the action back to the host every step anyway)
            prev_action = torch.where(first[:, None], torch.zeros_like(prev_action), prev_action)
            state = state.where(first, self.initial_state(first.shape[0]))
        w_z, w_a, w_h, w_e = self._split_weights()
        deter = self._recur(state, F.linear(prev_action, w_a), w_z)
        return self._make_state(deter, self._posterior_raw(deter, F.linear(embed, w_e), w_h), sample)

    # --- sequence unroll -------------------------------------------------------------------------------
    def observe(self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                state: Optional[RSSMState] = None, prev_action: Optional[torch.Tensor] = None,
                sample: bool = True) -> Tuple[RSSMState, RSSMState]:
        """Filter a (B, T) segment of embeddings. Row t consumes the previous action
        ``action[:, t-1]`` (zero where ``is_first``). Without ``state`` the segment starts fresh
        (row 0 is treated as ``is_first``); with ``state`` (batch (B,)) and ``prev_action`` (B, A)
        the filter continues from them (row 0 still resets where ``is_first[:, 0]``).

        Returns (posterior, prior), each with batch shape (B, T); the posterior's stoch is the
        per-step sample that was fed back into the recurrence, the prior's stoch a fresh sample.
        """
        B, T = embed.shape[:2]
        first = is_first.to(device=embed.device).bool()
        if state is None:
            first = first.clone()
            first[:, 0] = True
            state = self.initial_state(B)
        if prev_action is None:
            prev_action = torch.zeros_like(action[:, 0])
        prev = torch.cat([prev_action.unsqueeze(1), action[:, :-1]], 1)
        prev = prev * (~first).unsqueeze(-1).to(prev.dtype)
        w_z, w_a, w_h, w_e = self._split_weights()
        a_proj = F.linear(prev, w_a)  # (B, T, H): all rows at once
        e_proj = F.linear(embed, w_e)  # (B, T, H): all rows at once
        init = self.initial_state(B)
        # the recurrence reads only (deter, stoch) of the previous state; the steps where no row
        # resets skip the torch.where (one host read of the reset pattern for the whole segment)
        resets = first.any(0).tolist()
        first_col = first.unsqueeze(-1)
        deter, stoch = state.deter, state.stoch
        deters: List[torch.Tensor] = []
        raws: List[torch.Tensor] = []
        stochs: List[torch.Tensor] = []
        for t in range(T):  # per step: reset, z-part of the input layer, GRU, posterior, sample
            if resets[t]:
                deter = torch.where(first_col[:, t], init.deter, deter)
                stoch = torch.where(first_col[:, t], init.stoch, stoch)
            x = F.silu(self.img_in_norm(F.linear(stoch, w_z) + a_proj[:, t]))
            deter = self.gru(x, deter)
            raw = self._posterior_raw(deter, e_proj[:, t], w_h)
            stoch = self._draw(self._stats(raw), sample)
            deters.append(deter)
            raws.append(raw)
            stochs.append(stoch)
        deter = torch.stack(deters, 1)
        post = RSSMState(deter=deter, stoch=torch.stack(stochs, 1), **self._stats(torch.stack(raws, 1)))
        prior = self.prior(deter, sample=True)  # p(z_t | h_t) for all rows at once
        return post, prior

    def kl(self, lhs: RSSMState, rhs: RSSMState) -> torch.Tensor:
        """KL(lhs || rhs) per batch element (summed over latent dims)."""
        if self.discrete:
            return self.dist.kl(lhs.logits, rhs.logits)
        return self.dist.kl(lhs.mean, lhs.std, rhs.mean, rhs.std)

    def kl_balanced(self, post: RSSMState, prior: RSSMState) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(kl_dyn, kl_rep) = (KL(sg(post) || prior), KL(post || sg(prior)))`` per batch element."""
        if self.discrete:
            return self.dist.kl_balanced(post.logits, prior.logits)
        return self.kl(post.detach(), prior), self.kl(post, prior.detach())

    def entropy(self, state: RSSMState) -> torch.Tensor:
        if self.discrete:
            return self.dist.entropy(state.logits)
        return self.dist.entropy(state.mean, state.std)

    # --- uncertainty signals (docs/adaptive_horizon.md) ----------------------------------------------------
    def ensemble_stats(self, deter: torch.Tensor) -> Dict[str, torch.Tensor]:
        """The K extra priors at ``deter`` (..., deter): {'logits': (..., K, stoch, classes)} or
        {'mean', 'std': (..., K, D)}. The caller detaches ``deter`` (the heads never shape h)."""
        if self.prior_ensemble is None:
            raise ValueError("world_model.prior_heads=0: the RSSM has no extra prior heads")
        return self._stats(self.prior_ensemble(deter))

    def ensemble_kl(self, post: RSSMState) -> torch.Tensor:
        """KL(sg(q_t) || p_i(. | sg(h_t))) per row and head, (..., K): the extra priors' dynamics term."""
        stats = self.ensemble_stats(post.deter.detach())
        if self.discrete:
            return self.dist.kl(post.logits.detach().unsqueeze(-3), stats["logits"])
        return self.dist.kl(post.mean.detach().unsqueeze(-2), post.std.detach().unsqueeze(-2), stats["mean"], stats["std"])

    def kl_prediction(self, deter: torch.Tensor) -> torch.Tensor:
        """The KL head's raw output at ``deter`` (..., deter) -> (...): a prediction of symlog KL(q || p)."""
        if self.kl_head is None:
            raise ValueError("world_model.kl_head=False: the RSSM has no KL head")
        return self.kl_head(deter).squeeze(-1)

    def available_signals(self) -> Tuple[str, ...]:
        """The signals of :data:`UNCERTAINTY_SIGNALS` this RSSM can compute."""
        out = ["entropy"]
        if self.prior_ensemble is not None and self.prior_ensemble.heads >= 2 and self.discrete:
            out.append("disagreement")
        if self.kl_head is not None:
            out.append("kl_head")
        return tuple(out)

    def uncertainty(self, deter: torch.Tensor, kind: str, prior_logits: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Uncertainty of the prior step that produced a state with deterministic part ``deter``
        (..., deter) -> (...), float32, no gradient into h:

        * ``entropy``: H[p(z | h)] (nats; from ``prior_logits`` when given, which saves the prior pass);
        * ``disagreement``: mean pairwise JSD among the K extra priors (:func:`mean_pairwise_jsd`);
        * ``kl_head``: symexp of the KL head, the predicted KL(q || p) (nats).
        """
        deter = deter.detach()
        if kind == "entropy":
            if prior_logits is not None and self.discrete:
                return self.dist.entropy(prior_logits.float())
            return self.entropy(self.prior(deter, sample=False))
        if kind == "disagreement":
            if "disagreement" not in self.available_signals():
                raise ValueError("the 'disagreement' signal needs world_model.prior_heads >= 2 and the discrete latent")
            return mean_pairwise_jsd(self.dist.probs(self.ensemble_stats(deter)["logits"]))
        if kind == "kl_head":
            return symexp(self.kl_prediction(deter).float())
        raise ValueError(f"uncertainty kind={kind!r}: allowed values are {list(UNCERTAINTY_SIGNALS)}")
