"""Agents: Dreamer-SAC (the paper's method) and the baselines DreamerV3, SAC and PPO, all behind
the :class:`~dreamer_sac.agents.base.Agent` interface and built by :func:`make_agent`."""

from __future__ import annotations


def make_agent(cfg, device):
    """Build the agent named by ``cfg.algo`` for the task described by ``cfg.env``, with the
    compute precision resolved from ``cfg.train.precision`` for ``device``."""
    from dreamer_sac.utils.precision import resolve_precision

    precision = resolve_precision(cfg.train.precision, device)
    agent = _build_agent(cfg, device)
    return agent.set_precision(precision)


def _build_agent(cfg, device):
    env = cfg.env
    shape = dict(image_shape=env.image_shape, vector_dim=env.vector_dim, action_dim=env.action_dim)
    if cfg.algo == "dreamer-sac":
        from dreamer_sac.agents.dreamer_sac import DreamerSACAgent

        return DreamerSACAgent(cfg.world_model, cfg.sac, cfg.dreamer_sac, batch_size=cfg.train.batch_size,
                               seq_len=cfg.train.seq_len, device=device, **shape)
    if cfg.algo == "dreamerv3":
        from dreamer_sac.agents.dreamerv3 import DreamerV3Agent

        return DreamerV3Agent(cfg.world_model, cfg.dreamerv3, batch_size=cfg.train.batch_size,
                              seq_len=cfg.train.seq_len, device=device, **shape)
    if cfg.algo == "sac":
        from dreamer_sac.agents.model_free_sac import ModelFreeSACAgent

        return ModelFreeSACAgent(cfg.world_model, cfg.sac, cfg.sac_baseline, device=device, **shape)
    if cfg.algo == "ppo":
        from dreamer_sac.agents.ppo import PPOAgent

        return PPOAgent(cfg.world_model, cfg.ppo, device=device, **shape)
    raise ValueError(f"unknown algo {cfg.algo!r}")
