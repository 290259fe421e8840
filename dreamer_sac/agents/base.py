"""The small interface every agent implements, so one training loop serves all four algorithms.

    action, state = agent.act(obs, prev_action, is_first, state, explore=True)
    metrics       = agent.update(replay)             # off-policy agents: one training iteration
    agent.record(...)  / agent.ready()               # on-policy agents (PPO): own rollout buffer

``obs`` is a dict of numpy arrays batched over N environments (``image`` (N, C, H, W) uint8,
``vector`` (N, V)); actions are numpy (N, A) in [-1, 1]. Updates return named floats and log
nothing themselves; their phases are timed with :mod:`dreamer_sac.utils.timing`, which the trainer
reads (``time/<phase>``).
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Tuple

import numpy as np
import torch
from torch import nn

from dreamer_sac.utils.memory import keep_freed_memory
from dreamer_sac.utils.precision import RESOLVED


def obs_to_tensors(obs: Mapping[str, np.ndarray], device: torch.device) -> Tuple[torch.Tensor, torch.Tensor]:
    image = torch.as_tensor(np.asarray(obs["image"]), device=device)
    vector = torch.as_tensor(np.asarray(obs["vector"], dtype=np.float32), device=device)
    if image.dim() == 3:  # a single observation
        image, vector = image.unsqueeze(0), vector.unsqueeze(0)
    assert image.dtype == torch.uint8, f"image must be uint8, got {image.dtype}"
    return image, vector


class Agent(nn.Module):
    """Base class. Subclasses set ``on_policy`` and implement ``act`` and ``update``."""

    algo: str = "agent"
    on_policy: bool = False
    # resolved compute precision ("fp32" | "bf16"); make_agent sets it from train.precision
    precision: str = "fp32"

    def __init__(self, device: torch.device):
        super().__init__()
        self._device = torch.device(device)
        if self._device.type == "cpu":
            # every algorithm gets the same allocator, so equal-wall-time comparisons stay fair
            keep_freed_memory()

    @property
    def device(self) -> torch.device:
        return self._device

    def set_precision(self, precision: str) -> "Agent":
        """Set the resolved compute precision ("fp32" or "bf16") of this agent and of every
        submodule that has one (the world model: its training step, acting and imagination run
        under bf16 autocast). Parameters stay float32, so checkpoints load in either precision."""
        if precision not in RESOLVED:
            raise ValueError(f"precision must be one of {list(RESOLVED)} (resolve 'auto' first), got {precision!r}")
        holders = self._precision_holders()
        if not holders:
            # no submodule computes in bf16 (model-free SAC, PPO): the agent runs in float32 whatever was
            # asked, and says so (run_info.json records this, not the request)
            precision = "fp32"
        self.precision = precision
        for module in holders:
            module.precision = precision
        return self

    def _precision_holders(self) -> list:
        """The submodules that declare a compute precision (the world model: its networks run under
        bf16 autocast when it is "bf16")."""
        return [m for m in self.modules() if m is not self and isinstance(getattr(type(m), "precision", None), str)]

    @property
    def has_mixed_precision(self) -> bool:
        """Whether any part of this agent can compute under bf16 autocast (the world-model agents)."""
        return bool(self._precision_holders())

    def initial_state(self, n: int) -> Any:
        return None

    def act(self, obs: Mapping[str, np.ndarray], prev_action: np.ndarray, is_first: np.ndarray, state: Any,
            explore: bool) -> Tuple[np.ndarray, Any]:
        raise NotImplementedError

    def update(self, replay) -> Dict[str, float]:
        raise NotImplementedError

    # on-policy hooks (PPO); off-policy agents ignore them
    def record(self, obs, action, reward: float, terminated: bool, truncated: bool, next_obs) -> None:
        return None

    def ready(self) -> bool:
        return False

    # checkpointing: modules are this nn.Module's state_dict; optimisers listed here
    def optimizers(self) -> Dict[str, torch.optim.Optimizer]:
        return {}

    def extra_state(self) -> Dict[str, torch.Tensor]:
        """Non-parameter tensors to checkpoint (e.g. return-normaliser statistics)."""
        return {}

    def load_extra_state(self, tensors: Mapping[str, torch.Tensor]) -> None:
        return None

    def parameter_counts(self) -> Dict[str, int]:
        """Trainable parameters per child module; frozen copies (target networks, a Polyak target
        encoder) are not counted, and a child with none is left out."""
        counts = {name: sum(p.numel() for p in child.parameters() if p.requires_grad)
                  for name, child in self.named_children()}
        return {name: n for name, n in counts.items() if n}


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        from dreamer_sac.config import ConfigError

        raise ConfigError(f"device={name!r}: CUDA is not available on this machine (use device=cpu or auto)")
    return device


def random_actions(rng: np.random.Generator, n: int, action_dim: int) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, size=(n, action_dim)).astype(np.float32)
