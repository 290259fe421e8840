"""Model-free SAC baseline (paper Sec. 4.2; Haarnoja et al. 2018): the SAC learner of
:mod:`dreamer_sac.agents.sac` on the output of the shared observation encoder instead of RSSM latents.

The encoder (:class:`~dreamer_sac.agents.encoder.ObservationEncoder`, the world model's CNN + MLP
encoder) is trained by the critic loss only, the actor sees detached embeddings, and the target
at s' is computed with a Polyak-averaged *target encoder* feeding the target critics (SAC-AE /
DrQ practice, Yarats et al. 2019/2021: ``enc_bar <- (1 - tau_enc) enc_bar + tau_enc enc`` after
every update, tau_enc = 0.05). One iteration (:meth:`ModelFreeSACAgent.update`)::

    batch    = replay.sample_transitions(B)        T = 2 rows: row 0 = (o_t, a_t, r_t, term_t), row 1 = o_{t+1}
    s        = enc(o_t)                            with gradient (critic -> encoder)
    s'       = enc_bar(o_{t+1})                    no gradient (online enc when sac_baseline.target_encoder=False)
    y        = r_t + gamma (1 - term_t) V(s')      Eq. 18, V = min_i Qbar_i(s', a') - alpha log pi(a'|s'), a' ~ pi
    SAC.update(SACRows(critic_feat=s, critic_action=a_t, critic_target=y, actor_feat=sg(s)))
    enc_bar  <- lerp(enc_bar, enc, tau_enc)

A truncated transition keeps ``term_t = 0`` and bootstraps from ``o_{t+1}`` (the env's final
observation, stored on the final row; layout in :mod:`dreamer_sac.data`).
"""

from __future__ import annotations

import copy
from typing import Dict, Mapping

import numpy as np
import torch

from dreamer_sac.agents.base import Agent, obs_to_tensors
from dreamer_sac.agents.baselines_config import ModelFreeSACConfig
from dreamer_sac.agents.config import SACConfig
from dreamer_sac.agents.encoder import ObservationEncoder
from dreamer_sac.agents.sac import SAC, SACRows
from dreamer_sac.data import SequenceBatch
from dreamer_sac.utils import timing
from dreamer_sac.utils.optim import polyak_update
from dreamer_sac.world_model.config import WorldModelConfig

__all__ = ["ModelFreeSACAgent"]


class ModelFreeSACAgent(Agent):
    """SAC on ``ObservationEncoder`` embeddings (off-policy, trained from the shared replay)."""

    algo = "sac"
    on_policy = False

    def __init__(self, wm_cfg: WorldModelConfig, sac_cfg: SACConfig, cfg: ModelFreeSACConfig, image_shape,
                 vector_dim: int, action_dim: int, device):
        super().__init__(device)
        cfg.validate()
        self.cfg = cfg
        self.action_dim = int(action_dim)
        self.encoder = ObservationEncoder(wm_cfg, tuple(image_shape), vector_dim)
        self.embed_dim = self.encoder.embed_dim
        # None (not a submodule) when disabled, so such runs' checkpoints keep their old key set
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False) if cfg.target_encoder else None
        self.sac = SAC(sac_cfg, self.embed_dim, self.action_dim, extra_critic_params=self.encoder.parameters())
        # The SAC learner steps extra_critic_params with its critic optimiser at critic_lr; give the
        # encoder its own param group at sac_baseline.encoder_lr (same Adam, same eps, same clipping).
        self.sac.critic_opt = torch.optim.Adam(
            [{"params": list(self.sac.critic.parameters()), "lr": sac_cfg.critic_lr},
             {"params": list(self.encoder.parameters()), "lr": cfg.encoder_lr}],
            eps=sac_cfg.adam_eps)
        self.to(self.device)  # Adam state is created lazily, so moving after building the optimisers is safe

    # ------------------------------------------------------------------ acting
    def encode(self, image: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        return self.encoder(image, vector)

    @torch.no_grad()
    def act(self, obs: Mapping[str, np.ndarray], prev_action: np.ndarray, is_first: np.ndarray, state,
            explore: bool):
        """Sampled action when exploring, ``tanh(mean)`` when evaluating; (N, A) in [-1, 1]. Stateless."""
        image, vector = obs_to_tensors(obs, self.device)
        action = self.sac.act(self.encoder(image, vector), deterministic=not explore)
        return action.cpu().numpy(), None

    # ------------------------------------------------------------------ learning
    def critic_rows(self, batch: SequenceBatch):
        """(s, a, y): embeddings of row 0 (with gradient), actions of row 0 and the Eq. 18 targets
        ``y = r_0 + gamma (1 - terminated_0) V(enc(o_1))``, V without gradient."""
        assert batch.shape[1] == 2, f"expected T=2 transition segments, got shape {batch.shape}"
        dev = self.device
        with timing.phase("encoder"):
            s = self.encoder(batch.image[:, 0], batch.vector[:, 0])
            with torch.no_grad():
                next_encoder = self.target_encoder if self.target_encoder is not None else self.encoder
                s_next = next_encoder(batch.image[:, 1], batch.vector[:, 1])
        with timing.phase("targets"), torch.no_grad():
            y = self.sac.td_target(batch.reward[:, 0].to(dev), batch.cont[:, 0].to(dev), s_next)
        return s, batch.action[:, 0].to(dev, torch.float32), y

    def update(self, replay) -> Dict[str, float]:
        """One SAC iteration on ``sac_baseline.batch_size`` replay transitions; ``sac/*`` floats."""
        with timing.phase("sample"):
            batch = replay.sample_transitions(self.cfg.batch_size, self.device)
        s, a, y = self.critic_rows(batch)
        rows = SACRows(critic_feat=s, critic_action=a, critic_target=y, actor_feat=s.detach(), n_real=s.shape[0])
        metrics = self.sac.update(rows)
        self.polyak_target_encoder()
        out = {f"sac/{k}": v for k, v in metrics.items()}
        return out

    @torch.no_grad()
    def polyak_target_encoder(self) -> None:
        """``enc_bar <- enc_bar + tau_enc (enc - enc_bar)`` for every tensor (buffers copied)."""
        if self.target_encoder is None:
            return
        polyak_update(self.target_encoder, self.encoder, self.cfg.encoder_tau)

    def optimizers(self) -> Dict[str, torch.optim.Optimizer]:
        return {"actor": self.sac.actor_opt, "critic": self.sac.critic_opt, "alpha": self.sac.alpha_opt}
