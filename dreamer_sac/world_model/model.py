"""The world model: encoders + RSSM + decoders + multi-objective reward heads + continue head.

Independent of any RL algorithm (paper Sec. 3.1-3.3; DreamerV3, Hafner et al. 2023). See
docs/world_model.md for the layer list, the loss equations and the parameter count.
"""

from __future__ import annotations

import functools
from typing import Dict, Iterator, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..data import DEFAULT_REWARD_PARTS, RewardPart, SequenceBatch, sum_parts
from ..utils.guards import check_finite
from ..utils.optim import clip_grad_norm
from ..utils.precision import autocast
from .config import GRAD_HEAD_GROUPS, WorldModelConfig
from .distributions import make_bins, symexp, symlog, twohot_cross_entropy, twohot_decode
from .networks import (MLP, ImageDecoder, VectorDecoder, build_observation_encoders, encode_observation,
                       preprocess_image, set_norm_options)
from .rssm import RSSM, RSSMState

__all__ = ["WorldModel", "HEAD_GROUP_MODULES", "memory_order_flat"]


def memory_order_flat(x: torch.Tensor, *others: torch.Tensor) -> Tuple[torch.Tensor, ...]:
    """``x`` and ``others`` (same shape) as 1-D tensors whose element i is the same index of each:
    all are permuted by the dim order of ``x``'s memory layout (largest stride first) before
    flattening, so a dense ``x`` (contiguous, or channels-last over its last 3 dims) becomes a view,
    as does each of ``others`` with the same layout (any other layout is copied, still paired).
    For elementwise losses whose sum does not depend on the order of the elements."""
    if any(o.shape != x.shape for o in others):
        raise ValueError(f"memory_order_flat: shapes differ: {[tuple(t.shape) for t in (x, *others)]}")
    order = sorted(range(x.dim()), key=lambda d: (-x.stride(d), d))
    return tuple(t.permute(order).reshape(-1) for t in (x, *others))

# head group (cfg.grad_heads) -> attribute names of its modules, for the default reward parts
# (a model's own table is WorldModel.head_modules: one "<part>_head" per declared reward part)
HEAD_GROUP_MODULES: Dict[str, Tuple[str, ...]] = {
    "decoder": ("image_decoder", "vector_decoder"),
    "reward": tuple(f"{p.name}_head" for p in DEFAULT_REWARD_PARTS),
    "cont": ("cont_head",),
}
REPRESENTATION_MODULES: Tuple[str, ...] = ("image_encoder", "vector_encoder", "rssm")


def _mixed_precision(method):
    """Run a WorldModel method under its compute precision (``self.precision``): bf16 autocast
    for the networks; the outputs (states, predictions) are float32 either way."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        if self.precision == "fp32":
            return method(self, *args, **kwargs)
        with autocast(self.precision, self.device):
            return method(self, *args, **kwargs)

    return wrapper


class WorldModel(nn.Module):
    """RSSM world model with image + vector observations and a continuous action.

    Args:
        cfg: :class:`WorldModelConfig` (validated here).
        image_shape: (C, H, W) of the uint8 image observation, e.g. (5, 84, 84).
        vector_dim: size of the vector observation (125 in the paper).
        action_dim: size of the continuous action (2).
        reward_parts: the reward parts the environment declares
            (:class:`~dreamer_sac.data.RewardPart`; default the paper's three): one head
            ``<name>_head`` each, an MSE head (1 output) or a two-hot head (``reward_bins``).
    """

    # compute precision of the networks, "fp32" or "bf16" (set by the agent from train.precision;
    # see dreamer_sac/utils/precision.py). Parameters, optimiser state and losses are float32 always.
    precision: str = "fp32"

    def __init__(self, cfg: WorldModelConfig, image_shape: Tuple[int, int, int], vector_dim: int, action_dim: int,
                 reward_parts: Sequence[RewardPart] = DEFAULT_REWARD_PARTS):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.image_shape = tuple(int(v) for v in image_shape)
        self.vector_dim, self.action_dim = int(vector_dim), int(action_dim)
        U, L = cfg.mlp_units, cfg.mlp_layers
        # encoders (Sec. 3.1): e_t = concat(CNN(I_t), MLP(symlog v_t))
        self.image_encoder, self.vector_encoder = build_observation_encoders(cfg, self.image_shape, self.vector_dim)
        self.embed_dim = self.image_encoder.out_dim + self.vector_encoder.out_dim
        # latent dynamics (Sec. 3.2)
        self.rssm = RSSM(cfg, self.embed_dim, self.action_dim)
        Fd = cfg.feature_dim
        # observation model p(o_t | s_t)
        self.image_decoder = ImageDecoder(Fd, self.image_encoder, cfg.cnn_kernel, cfg.decoder_proj, U,
                                          depth=cfg.decoder_depth or None)
        self.vector_decoder = VectorDecoder(Fd, self.vector_dim, U, L)
        # reward heads p(r | s_t, a_t) (Sec. 3.3) and continue head p(c | s_t, a_t); zero-init reward outputs
        # (built in declaration order: the paper's three give the parameter names and the
        # initialisation order of before, r_eff_head, r_lane_head, r_term_head).
        # cfg.head_input='next_state': they read feature(s_{t+1}) instead (DreamerV3's alignment)
        FA = Fd + self.action_dim if cfg.head_input == "state_action" else Fd
        self.reward_parts: Tuple[RewardPart, ...] = tuple(reward_parts)
        if not self.reward_parts or len({p.name for p in self.reward_parts}) != len(self.reward_parts):
            raise ValueError(f"reward_parts must be distinct, at least one, got {[p.name for p in self.reward_parts]}")
        for part in self.reward_parts:
            self.add_module(f"{part.name}_head", MLP(FA, 1 if part.loss == "mse" else cfg.reward_bins, U, L,
                                                     out_init="zero"))
        self.head_modules: Dict[str, Tuple[str, ...]] = {
            **HEAD_GROUP_MODULES, "reward": tuple(f"{p.name}_head" for p in self.reward_parts)}
        self.cont_head = MLP(FA, 1, U, L)
        self.register_buffer("bins", make_bins(cfg.reward_bins, cfg.bins_low, cfg.bins_high), persistent=False)
        # LayerNorm numerics under bf16 (issue 15): float32 statistics and weight/bias gradients
        set_norm_options(self, cfg.norm_precision, compiled=cfg.compile_channel_norm)
        # the optimiser is owned here so checkpointing can save self.optimizer.state_dict()
        # (fused=True measured no faster on CPU: benchmarks/results/ablations/fused_adam.json)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=cfg.lr, eps=cfg.eps)

    # ------------------------------------------------------------------------------------------
    # parameter groups
    # ------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.bins.device

    @property
    def feature_dim(self) -> int:
        return self.cfg.feature_dim

    def representation_parameters(self) -> Iterator[nn.Parameter]:
        """Encoders + RSSM: what a detached head group does not send gradients into."""
        for name in REPRESENTATION_MODULES:
            yield from getattr(self, name).parameters()

    def head_parameters(self, group: str) -> Iterator[nn.Parameter]:
        for name in self.head_modules[group]:
            yield from getattr(self, name).parameters()

    def parameter_counts(self) -> Dict[str, int]:
        """Trainable parameters per top-level module, plus 'total'."""
        counts = {name: sum(p.numel() for p in m.parameters() if p.requires_grad) for name, m in self.named_children()}
        counts["rssm"] = sum(p.numel() for p in self.rssm.parameters() if p.requires_grad)
        counts["total"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return counts

    # ------------------------------------------------------------------------------------------
    # state API
    # ------------------------------------------------------------------------------------------
    def initial_state(self, batch_size: int) -> RSSMState:
        return self.rssm.initial_state(batch_size)

    def feature(self, state: RSSMState) -> torch.Tensor:
        """concat(h, flatten(z)): (..., feature_dim)."""
        return self.rssm.feature(state)

    def encode(self, image: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        """uint8 image (..., C, H, W) and vector (..., V) -> embedding (..., embed_dim)."""
        return encode_observation(self.image_encoder, self.vector_encoder, image, vector, self.device)

    # Time alignment of a (B, T) segment (see dreamer_sac/data.py), row t:
    #
    #   row t        :  0       1       2      ...   L-1        L    | L+1 (next episode) ...
    #   obs          :  o_0     o_1     o_2    ...   o_{L-1}    o_L  | o'_0
    #   action       :  a_0     a_1     a_2    ...   a_{L-1}    0    | a'_0
    #   r_eff/lane/term: r_0    r_1     r_2    ...   r_{L-1}    0    | r'_0      r_t = R(o_t, a_t)
    #   cont         :  1       1       1      ...   1-d        1    | 1         c_t = 1 - terminated_t
    #   is_first     :  1       0       0      ...   0          0    | 1
    #   is_last      :  0       0       0      ...   0          1    | 0         (valid = 1 - is_last)
    #
    #   RSSM input   :  0*      a_0     a_1    ...   a_{L-2}    a_{L-1} | 0*     prev action = action[:, t-1]
    #   state        :  s_0     s_1     s_2    ...   s_{L-1}    s_L  | s'_0      (* = reset to initial state)
    #   decoder      :  o_0 from s_0, ... on every row (incl. is_last)
    #   KL           :  every row
    #   reward/cont  :  heads(s_t, a_t) -> r_t, c_t on rows with valid == 1 only
    #                   (head_input='next_state': heads(s_{t+1}) -> r_t, c_t, rows 0..T-2 with valid == 1;
    #                    the segment's last row has no s_{t+1} in the segment and trains no head)
    #
    # Row 0 of every segment is treated as is_first (each sampled segment starts fresh).
    #
    # Burn-in (train.burn_in = K > 0; the paper: 0): the sampled segment has K + T rows. Rows
    # 0..K-1 are only filtered (encoder + posterior recurrence, no gradient, no loss); rows
    # K..K+T-1 are the segment above, but their filter continues from the last burn-in state
    # s_{K-1} with prev action a_{K-1} instead of resetting (row K still resets where is_first):
    #
    #   row          :  0 .. K-1                    | K        K+1   ...  K+T-1
    #   filtered     :  s_0 .. s_{K-1} (no_grad)    | s_K      s_{K+1} ... (from s_{K-1}, a_{K-1})
    #   losses       :  none                        | decoder, KL, heads as above
    #   returned     :  none                        | the (B, T) posteriors, the T rows of the batch
    def observe(self, image: torch.Tensor, vector: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor,
                sample: bool = True) -> Tuple[RSSMState, RSSMState]:
        """Posterior and prior states over a (B, T) segment (batch shape (B, T) each).

        image (B, T, C, H, W) uint8, vector (B, T, V), action (B, T, A), is_first (B, T).
        The embedding is computed for all B*T rows at once; only the recurrence runs per step.
        """
        dev = self.device
        embed = self.encode(image, vector)
        return self.rssm.observe(embed, action.to(dev, torch.float32), is_first.to(dev), sample=sample)

    @_mixed_precision
    def obs_step(self, state: Optional[RSSMState], prev_action: torch.Tensor, image: torch.Tensor,
                 vector: torch.Tensor, is_first: torch.Tensor, sample: bool = True) -> RSSMState:
        """One filtering step for N envs while acting: image (N, C, H, W) uint8, vector (N, V),
        prev_action (N, A), is_first (N,). ``state=None`` starts every env fresh."""
        dev = self.device
        image, vector = torch.as_tensor(image), torch.as_tensor(vector)
        n = image.shape[0]
        if state is None:
            state = self.initial_state(n)
            is_first = torch.ones(n, device=dev)
        prev_action = torch.as_tensor(prev_action).to(dev, torch.float32).reshape(n, self.action_dim)
        is_first = torch.as_tensor(is_first).to(dev).reshape(n)
        embed = self.encode(image, vector)
        return self.rssm.obs_step(state, prev_action, embed, is_first, sample=sample)

    @_mixed_precision
    def imagine_step(self, state: RSSMState, action: torch.Tensor, sample: bool = True) -> RSSMState:
        """Next prior state p(z' | f(h, z, a)) (sampled) for any leading batch shape."""
        return self.rssm.img_step(state, action, sample=sample)

    @_mixed_precision
    def uncertainty(self, deter: torch.Tensor, kind: str, prior_logits: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Uncertainty signal ``kind`` (entropy | disagreement | kl_head) of the prior step that made a
        state with deterministic part ``deter`` (..., deter) -> (...) float32 (:meth:`RSSM.uncertainty`)."""
        return self.rssm.uncertainty(deter, kind, prior_logits)

    def available_signals(self) -> Tuple[str, ...]:
        """The uncertainty signals this model's heads provide (``entropy`` always)."""
        return self.rssm.available_signals()

    # ------------------------------------------------------------------------------------------
    # heads
    # ------------------------------------------------------------------------------------------
    def _head_input(self, feature: Optional[torch.Tensor], action: Optional[torch.Tensor],
                    next_feature: Optional[torch.Tensor] = None) -> torch.Tensor:
        """What the heads read for the transition (s_t, a_t) -> s_{t+1} (``cfg.head_input``):
        concat(feature(s_t), a_t), or feature(s_{t+1})."""
        if self.cfg.head_input == "next_state":
            if next_feature is None:
                raise ValueError("world_model.head_input='next_state': the reward and continue heads read the "
                                 "feature of the state the transition leads to; pass next_feature")
            return next_feature
        return torch.cat([feature, action.to(feature.dtype)], -1)

    def _reward_outputs(self, x: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Each reward head's raw output at head input ``x``: the prediction (mse) or the logits (twohot)."""
        return {p.name: (getattr(self, f"{p.name}_head")(x).squeeze(-1) if p.loss == "mse"
                         else getattr(self, f"{p.name}_head")(x)) for p in self.reward_parts}

    def _expected_rewards(self, outputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Expected value of each part from :meth:`_reward_outputs` (two-hot logits decoded)."""
        return {p.name: (outputs[p.name] if p.loss == "mse" else twohot_decode(outputs[p.name], self.bins,
                                                                                self.cfg.twohot_decode))
                for p in self.reward_parts}

    @_mixed_precision
    def heads(self, feature: torch.Tensor, action: torch.Tensor,
              next_feature: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        """Expected value of every reward part (two-hot ones decoded), their sum 'reward', and the
        continue probability 'cont' of the transition (s_t, a_t) -> s_{t+1}; each of shape
        feature.shape[:-1]. ``next_feature`` = feature(s_{t+1}), needed with head_input='next_state'
        (and ignored otherwise)."""
        x = self._head_input(feature, action, next_feature)
        out = self._expected_rewards(self._reward_outputs(x))
        rewards = dict(out)
        out["cont"] = torch.sigmoid(self.cont_head(x).squeeze(-1))
        out["reward"] = sum_parts(rewards)
        return out

    @_mixed_precision
    def reward(self, feature: torch.Tensor, action: torch.Tensor,
               next_feature: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Total predicted reward, the sum of the parts' expectations (paper Eq. 6:
        E[R_eff] + E[R_lane] + E[R_term]); ``next_feature`` as in :meth:`heads`."""
        return sum_parts(self._expected_rewards(self._reward_outputs(self._head_input(feature, action, next_feature))))

    @_mixed_precision
    def cont(self, feature: torch.Tensor, action: torch.Tensor,
             next_feature: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Continue probability p(c = 1 | s_t, a_t); ``next_feature`` as in :meth:`heads`."""
        return torch.sigmoid(self.cont_head(self._head_input(feature, action, next_feature)).squeeze(-1))

    @_mixed_precision
    def decode(self, feature: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Reconstructions: 'image' in [-0.5, 0.5] space (add 0.5, * 255 for pixels), 'vector' (symexp'd)."""
        return {"image": self.image_decoder(feature), "vector": symexp(self.vector_decoder(feature))}

    # ------------------------------------------------------------------------------------------
    # loss / training
    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def _burn_in_state(self, context: SequenceBatch, sample: bool) -> Tuple[RSSMState, torch.Tensor]:
        """The filter over the burn-in rows (see the alignment above): the posterior state of their
        last row (batch (B,)) and its action (B, A), where the trained rows continue from."""
        post, _ = self.observe(context.image, context.vector, context.action, context.is_first, sample=sample)
        return post[:, -1], context.action[:, -1].to(self.device, torch.float32)

    def _split_burn_in(self, batch: SequenceBatch, burn_in: int, sample: bool):
        """(the trained rows, the state and prev action they continue from) of a segment whose first
        ``burn_in`` rows are burn-in; (batch, None, None) without burn-in."""
        burn_in = int(burn_in)
        if burn_in == 0:
            return batch, None, None
        T = batch.shape[1]
        if not 0 < burn_in < T:
            raise ValueError(f"burn_in={burn_in} must leave rows to train on: the segment has {T} rows")
        state, prev_action = self._burn_in_state(batch.time_slice(0, burn_in), sample)
        return batch.time_slice(burn_in), state, prev_action

    def _loss(self, batch: SequenceBatch, sample: bool = True, burn_in: int = 0):
        cfg = self.cfg
        dev = self.device
        b, start, start_action = self._split_burn_in(batch.to(dev), burn_in, sample)
        # the scaled image is both the encoder's input and the decoder's target: convert it once,
        # channels-last (the layout the convs use and the decoder's output has; the uint8 copy is cheap)
        image = b.image
        lead = image.shape[:-3]
        flat = image.reshape(-1, *image.shape[-3:])
        if self.image_encoder.channels_last:
            flat = flat.contiguous(memory_format=torch.channels_last)
        target = preprocess_image(flat).reshape(image.shape)  # (B, T, C, H, W), channels-last strides
        embed = torch.cat([self.image_encoder(target), self.vector_encoder(b.vector.to(torch.float32))], -1)
        post, prior = self.rssm.observe(embed, b.action.float(), b.is_first, state=start, prev_action=start_action,
                                        sample=sample)
        feat = self.feature(post)
        # gradient routing (ablations A5/A6): a group not in grad_heads reads a detached feature
        inp = {g: (feat if g in cfg.grad_heads else feat.detach()) for g in GRAD_HEAD_GROUPS}

        raw: Dict[str, torch.Tensor] = {}
        # observation NLL (unit-variance Gaussian up to a constant): sum over pixels / dims, mean over (B, T)
        # = (pred - target)^2 summed over pixels, mean over (B, T); one fused kernel
        # (over both tensors flattened in the decoder output's memory order: the sum is the same,
        # but torch's reduction over a 5-D channels-last tensor is ~2x slower than over a flat view)
        pred, flat_target = memory_order_flat(self.image_decoder(inp["decoder"]), target)
        raw["image"] = F.mse_loss(pred, flat_target, reduction="sum") / lead.numel()
        raw["vector"] = (self.vector_decoder(inp["decoder"]) - symlog(b.vector)).pow(2).sum(-1).mean()

        # reward (Eq. 16) and continue heads, one row per transition t (see the alignment above):
        # read (s_t, a_t), or s_{t+1} with head_input='next_state' (then the targets of rows 0..T-2);
        # masked to rows carrying a transition, terminal rows weighted by world_model.terminal_weight
        # (1 = the paper's plain mean)
        last = -1 if cfg.head_input == "next_state" else None  # next_state: rows 0..T-2 carry a target

        def rows(x: torch.Tensor) -> torch.Tensor:
            return x[:, :last]

        head_x = {g: self._head_input(inp[g], b.action, inp[g][:, 1:]) for g in ("reward", "cont")}
        valid, terminated = rows(b.valid), rows(b.terminated)
        mask = valid if cfg.terminal_weight == 1.0 else valid * (1.0 + (cfg.terminal_weight - 1.0) * terminated)
        denom = mask.sum().clamp(min=1.0)

        def masked_mean(x: torch.Tensor) -> torch.Tensor:
            return (x * mask).sum() / denom

        def valid_mean(x: torch.Tensor) -> torch.Tensor:  # the metrics: every transition row alike
            return (x * valid).sum() / valid.sum().clamp(min=1.0)

        # one loss per declared reward part: MSE, or two-hot cross-entropy (paper Eq. 16 for the three)
        reward_out = self._reward_outputs(head_x["reward"])
        for p in self.reward_parts:
            target_r = rows(b.rewards[p.name])
            if p.loss == "mse":
                raw[p.name] = masked_mean((reward_out[p.name] - target_r).pow(2))
            else:
                raw[p.name] = masked_mean(twohot_cross_entropy(reward_out[p.name], target_r, self.bins,
                                                               cfg.twohot_decode))
        cont_logit = self.cont_head(head_x["cont"]).squeeze(-1)
        cont_target = rows(b.cont)
        raw["cont"] = masked_mean(F.binary_cross_entropy_with_logits(cont_logit, cont_target, reduction="none"))

        # KL balancing (DreamerV3) with free bits, per step, then mean over (B, T)
        kl_dyn, kl_rep = self.rssm.kl_balanced(post, prior)  # KL(sg(q) || p), KL(q || sg(p))
        raw["kl_dyn"] = torch.clamp(kl_dyn, min=cfg.free_nats).mean()
        raw["kl_rep"] = torch.clamp(kl_rep, min=cfg.free_nats).mean()

        # uncertainty heads (off by default): trained on the real rows from a detached h, so they
        # fit the posterior without shaping the representation
        if self.rssm.prior_ensemble is not None:  # like the prior's dynamics term, per extra prior
            raw["prior_heads"] = torch.clamp(self.rssm.ensemble_kl(post), min=cfg.free_nats).mean()
        if self.rssm.kl_head is not None:  # symlog MSE to the row's KL(q || p)
            raw["kl_head"] = (self.rssm.kl_prediction(post.deter.detach()) - symlog(kl_rep.detach())).pow(2).mean()

        # the ONE place where scales are applied and the total is formed
        scales = {**{p.name: p.scale for p in self.reward_parts}, **cfg.loss_scales,
                  "prior_heads": cfg.kl_dyn_scale, "kl_head": 1.0}
        losses = {k: scales[k] * v for k, v in raw.items()}
        losses["total"] = torch.stack(list(losses.values())).sum()

        with torch.no_grad():
            mt: Dict[str, torch.Tensor] = {f"{k}_loss": v.detach() for k, v in losses.items()}
            mt["kl"] = kl_rep.detach().mean()
            mt["post_entropy"] = self.rssm.entropy(post).mean()
            mt["prior_entropy"] = self.rssm.entropy(prior).mean()
            r_pred = sum_parts(self._expected_rewards(reward_out))
            mt["reward_mae"] = valid_mean((r_pred - rows(b.reward)).abs())
            mt["cont_acc"] = valid_mean(((cont_logit > 0).float() == cont_target).float())
        return losses, post, mt

    @staticmethod
    def _to_floats(mt: Dict[str, torch.Tensor]) -> Dict[str, float]:
        """One host sync for all metrics."""
        keys = list(mt)
        vals = torch.stack([mt[k].detach().float().reshape(()) for k in keys]).tolist()
        return dict(zip(keys, vals))

    def loss(self, batch: SequenceBatch, sample: bool = True,
             burn_in: int = 0) -> Tuple[Dict[str, torch.Tensor], RSSMState, Dict[str, float]]:
        """World-model losses on a (B, T) SequenceBatch (its first ``burn_in`` rows only warm up
        the filter: losses and posterior are over the other T - burn_in rows; see ``observe``'s
        comment).

        Returns ``(losses, posterior, metrics)``: ``losses`` maps image, vector, each reward part
        (r_eff, r_lane, r_term by default), cont, kl_dyn, kl_rep (each already multiplied by its config scale) and total
        (their sum) to scalar tensors; ``posterior`` has batch shape (B, T) (not detached);
        ``metrics`` are python floats.
        """
        with autocast(self.precision, self.device):
            losses, post, mt = self._loss(batch, sample, burn_in)
        return losses, post, self._to_floats(mt)

    def train_step(self, batch: SequenceBatch, burn_in: int = 0) -> Tuple[RSSMState, Dict[str, float]]:
        """One Adam step on the world-model loss (grad-norm clipped at cfg.grad_clip).

        Returns the detached posterior states (B, T - burn_in) (the starts for imagination / SAC
        inputs) and float metrics, including ``grad_norm`` (before clipping). ``burn_in``: see
        :meth:`loss`.
        """
        self.optimizer.zero_grad(set_to_none=True)
        # forward under the compute precision (bf16 autocast: convs / Linear in bf16, every loss
        # term float32); backward outside autocast, as torch.autocast prescribes
        with autocast(self.precision, self.device):
            losses, post, mt = self._loss(batch, burn_in=burn_in)
        losses["total"].backward()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        mt["grad_norm"] = clip_grad_norm(params, self.cfg.grad_clip)  # <= 0: measured, not clipped
        # NaN guard (issue 7): name the offending loss and leave the parameters untouched
        check_finite({**{f"world_model/{k}": v for k, v in losses.items()}, "world_model/grad_norm": mt["grad_norm"]})
        self.optimizer.step()
        return post.detach(), self._to_floats(mt)
