"""What Dreamer-SAC and the DreamerV3 baseline share: the world model, acting by posterior
filtering, the H-step prior rollout (imagination) and the world-model step of every iteration.

A subclass supplies its policy twice: :meth:`WorldModelAgent.policy_act` (acting in the
environment) and a ``policy`` callable handed to :meth:`WorldModelAgent.imagine` (acting in
imagination). Indexing of one rollout (as in :mod:`dreamer_sac.agents.targets`)::

    k        0      1      ...   H-1      H
    state    s_0    s_1    ...   s_{H-1}  s_H        s_0 = the start states (detached posteriors)
    action   a_0    a_1    ...   a_{H-1}             (a_k, u_k) = policy(feature(s_k))
    reward   r_0    r_1    ...   r_{H-1}             r_k = heads(s_k, a_k, s_{k+1})["reward"]   (paper Eq. 6)
    cont     c_0    c_1    ...   c_{H-1}             c_k = heads(s_k, a_k, s_{k+1})["cont"]

(the heads read (s_k, a_k), the paper's R(s_t, a_t), or s_{k+1} with world_model.head_input='next_state')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Mapping, Tuple

import numpy as np
import torch

from dreamer_sac.agents.base import Agent, obs_to_tensors
from dreamer_sac.data import SequenceBatch
from dreamer_sac.utils import timing
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.model import WorldModel
from dreamer_sac.world_model.rssm import RSSMState

Tensor = torch.Tensor

# feature (N, F) -> (action sent to the world model (N, A), the policy's raw sample u (N, A))
ImaginationPolicy = Callable[[Tensor], Tuple[Tensor, Tensor]]

__all__ = ["WorldModelAgent", "Rollout", "ImaginationPolicy"]


@dataclass
class Rollout:
    """One batch of imagined trajectories (see the module docstring for the indexing).

    ``feat`` (H+1, N, F); ``action`` (what the world model was stepped with) and ``raw_action``
    (the policy's raw sample; the same tensor when the policy does not clip) (H, N, A);
    ``reward`` / ``cont`` (H, N).
    """

    feat: Tensor
    raw_action: Tensor
    action: Tensor
    reward: Tensor
    cont: Tensor


class WorldModelAgent(Agent):
    """Base of the agents that learn a :class:`WorldModel` and act on its latent features.

    Subclasses implement :meth:`policy_act` and ``update`` (which starts with
    :meth:`world_model_step`), and build their actor-critic after calling this ``__init__``.
    """

    def __init__(self, wm_cfg: WorldModelConfig, image_shape, vector_dim: int, action_dim: int, batch_size: int,
                 seq_len: int, device, reward_parts=None, terminal_fraction: float = 0.0, burn_in: int = 0):
        super().__init__(device)
        self.batch_size, self.seq_len = int(batch_size), int(seq_len)
        self.terminal_fraction = float(terminal_fraction)  # train.terminal_fraction (SequenceReplay.sample)
        self.burn_in = int(burn_in)  # train.burn_in: rows sampled before each segment to warm up the filter
        if self.burn_in < 0:
            raise ValueError(f"burn_in must be >= 0, got {burn_in}")
        self.action_dim = int(action_dim)
        # one reward head per part the environment declares (None: the paper's three)
        self.world_model = WorldModel(wm_cfg, tuple(image_shape), vector_dim, action_dim,
                                      **({} if reward_parts is None else {"reward_parts": reward_parts}))

    # ------------------------------------------------------------------ acting
    def policy_act(self, feat: Tensor, deterministic: bool) -> Tensor:
        """Environment action (N, A) in [-1, 1] from latent features (N, F)."""
        raise NotImplementedError

    @torch.inference_mode()  # (measured a few % faster than no_grad per step; the state only comes back here)
    def act(self, obs: Mapping[str, np.ndarray], prev_action: np.ndarray, is_first: np.ndarray, state,
            explore: bool):
        """Filter the latent state with the posterior (``world_model.obs_step``) and act on its feature.

        ``explore=True``: sampled latent and a policy sample. ``explore=False``: posterior mode and
        the policy's deterministic action, so the same inputs give the same action.
        """
        image, vector = obs_to_tensors(obs, self.device)
        n = image.shape[0]
        prev = torch.as_tensor(np.asarray(prev_action, dtype=np.float32), device=self.device).reshape(n, -1)
        first = torch.as_tensor(np.asarray(is_first, dtype=np.float32), device=self.device).reshape(n)
        state = self.world_model.obs_step(state, prev, image, vector, first, sample=explore)
        action = self.policy_act(self.world_model.feature(state), deterministic=not explore)
        return action.cpu().numpy(), state

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def imagine(self, policy: ImaginationPolicy, start: RSSMState, horizon: int) -> Rollout:
        """Roll the prior ``horizon`` steps from ``start`` (batch (N,)) with ``policy``, without gradient.

        The random draws alternate policy sample, prior sample, step by step; the reward and
        continue heads then run once over all H*N (state, action) pairs.
        """
        wm = self.world_model
        state = start
        feats = [wm.feature(state)]
        raws, actions = [], []
        for _ in range(horizon):
            action, raw = policy(feats[-1])
            state = wm.imagine_step(state, action)
            raws.append(raw)
            actions.append(action)
            feats.append(wm.feature(state))
        feat = torch.stack(feats)
        action = torch.stack(actions)
        raw = action if all(r is a for r, a in zip(raws, actions)) else torch.stack(raws)
        heads = wm.heads(feat[:-1], action, feat[1:])  # reward (Eq. 6) and continue of each transition
        return Rollout(feat, raw, action, heads["reward"], heads["cont"])

    def world_model_step(self, replay) -> Tuple[SequenceBatch, RSSMState, Dict[str, float]]:
        """Steps 1-2 of every world-model agent's iteration: sample B x T real rows, one
        world-model update; returns (batch, detached posterior states (B, T), metrics). Shared by
        Dreamer-SAC and the DreamerV3 baseline so both train the world model identically.

        With ``train.burn_in`` = K the replay gives K + T rows per segment, the world model filters
        the first K without loss (``WorldModel.loss``), and the batch returned is the last T rows,
        aligned with the posteriors: the actor-critic never sees the burn-in rows."""
        K = self.burn_in
        with timing.phase("sample"):
            batch = replay.sample(self.batch_size, K + self.seq_len, self.device,
                                  terminal_fraction=self.terminal_fraction, burn_in=K)
        with timing.phase("world_model"):
            posterior, metrics = self.world_model.train_step(batch, burn_in=K)
        return (batch.time_slice(K) if K else batch), posterior, metrics
