"""Agents: Dreamer-SAC (the paper's method) and the baselines DreamerV3, SAC and PPO, all behind
the :class:`~dreamer_sac.agents.base.Agent` interface, listed in :mod:`dreamer_sac.agents.registry`
and built by :func:`make_agent`."""

from __future__ import annotations


def make_agent(cfg, device):
    """Build the agent named by ``cfg.algo`` for the task described by ``cfg.env``, with the
    compute precision resolved from ``cfg.train.precision`` for ``device``."""
    from dreamer_sac.utils.precision import resolve_precision

    precision = resolve_precision(cfg.train.precision, device)
    agent = _build_agent(cfg, device)
    return agent.set_precision(precision)


def _build_agent(cfg, device):
    from dreamer_sac.agents import registry

    env = cfg.env
    shape = dict(image_shape=env.image_shape, vector_dim=env.vector_dim, action_dim=env.action_dim)
    try:
        spec = registry.get(cfg.algo)
    except KeyError as exc:
        raise ValueError(str(exc.args[0])) from None
    return spec.build(cfg, device, shape)
