"""The environment kinds ``env.kind`` picks from: kind -> environment class.

An environment class takes ``(env_config, scenarios=...)`` and declares its reward parts as the
class attribute ``reward_parts`` (a tuple of :class:`~dreamer_sac.envs.rewards.RewardPart`; default the
paper's three), which the replay columns, the world-model reward heads and the evaluation's
per-part sums are built from (docs/adding_an_environment.md)::

    register_env("my-task", MyTaskEnv)      # then --set env.kind=my-task

The package's two kinds are named lazily ("module:Class") so that looking one up imports no
simulator.
"""

from __future__ import annotations

import importlib
from typing import Dict, Tuple, Union

from dreamer_sac.envs.rewards import DEFAULT_REWARD_PARTS, RewardPart
from dreamer_sac.utils.names import LiveNames

_KINDS: Dict[str, Union[str, type]] = {
    "metadrive": "dreamer_sac.envs.driving:MetaDriveCCEnv",
    "fake": "dreamer_sac.envs.fake:FakeDrivingEnv",
}


def register_env(kind: str, env_class: Union[type, str], replace: bool = False) -> None:
    """Make ``env.kind=<kind>`` build ``env_class`` (a class or ``"module:Class"``)."""
    if kind in _KINDS and not replace:
        raise ValueError(f"environment kind {kind!r} is already registered")
    _KINDS[kind] = env_class


def unregister_env(kind: str) -> None:
    _KINDS.pop(kind, None)


def kinds() -> Tuple[str, ...]:
    return tuple(_KINDS)


def env_class(kind: str) -> type:
    """The class registered for ``kind`` (imported if it was named as ``"module:Class"``)."""
    try:
        target = _KINDS[kind]
    except KeyError:
        raise KeyError(f"unknown environment kind {kind!r}; registered: {list(_KINDS)}") from None
    if isinstance(target, str):
        module, name = target.split(":")
        target = getattr(importlib.import_module(module), name)
    return target


def declared_reward_parts(kind: str) -> Tuple[RewardPart, ...]:
    """The reward parts the environment of ``kind`` declares (checked: RewardParts, distinct names)."""
    parts = tuple(getattr(env_class(kind), "reward_parts", DEFAULT_REWARD_PARTS))
    if not parts or not all(isinstance(p, RewardPart) for p in parts) or len({p.name for p in parts}) != len(parts):
        raise ValueError(f"environment kind {kind!r}: reward_parts must be distinct RewardPart declarations, "
                         f"at least one, got {parts!r}")
    return parts


class EnvKinds(LiveNames):
    """A live, read-only view of the registered kinds (``env.kind``'s choices)."""

    def __init__(self):
        super().__init__(kinds)
