"""Test helpers shared across test modules (import with ``from helpers import ...``)."""

from __future__ import annotations

from typing import Tuple

import torch

from dreamer_sac.data import SequenceBatch


def random_sequence_batch(B: int, T: int, image_shape: Tuple[int, int, int], vector_dim: int, action_dim: int,
                          seed: int = 0, structured: bool = False) -> SequenceBatch:
    """A random (B, T) SequenceBatch laid out as in dreamer_sac/data.py, with episode boundaries.

    Row b: segments with even b start at an episode start (is_first on row 0); every row b has
    one episode end inside the segment at row ``e = 2 + b % (T - 3)`` (``is_last`` at e, zero
    action/rewards there, ``is_first`` at e + 1 when it fits). The transition on row e - 1 is a
    crash (terminated, r_term = -40) for b % 3 == 0, an arrival (terminated, r_term = +10) for
    b % 3 == 1 and a time-limit truncation (truncated, not terminated) for b % 3 == 2.

    ``structured=True`` draws smooth, low-dimensional images (a random per-row, per-channel brightness
    ramp plus a bar that moves with t) that a small model can learn quickly; otherwise pixels are uniform uint8 noise.
    Requires T >= 4.
    """
    if T < 4:
        raise ValueError("random_sequence_batch needs T >= 4")
    g = torch.Generator().manual_seed(seed)
    C, H, W = image_shape
    if structured:
        level = torch.rand(B, T, C, 1, 1, generator=g)
        ys = torch.linspace(0, 1, H).view(1, 1, 1, H, 1)
        xs = torch.linspace(0, 1, W).view(1, 1, 1, 1, W)
        pos = torch.linspace(0, 1, T).view(1, T, 1, 1, 1)
        bar = (torch.abs(xs - pos) < 0.15).float()
        img = 0.5 * level + 0.3 * ys * level + 0.4 * bar
        image = (img.clamp(0, 1) * 255).to(torch.uint8).expand(B, T, C, H, W).contiguous()
    else:
        image = torch.randint(0, 256, (B, T, C, H, W), generator=g, dtype=torch.uint8)
    vector = torch.randn(B, T, vector_dim, generator=g) * 3.0
    action = torch.rand(B, T, action_dim, generator=g) * 2.0 - 1.0
    r_eff = torch.rand(B, T, generator=g)
    r_lane = -torch.rand(B, T, generator=g)
    r_term = torch.zeros(B, T)
    terminated = torch.zeros(B, T)
    truncated = torch.zeros(B, T)
    is_first = torch.zeros(B, T)
    is_last = torch.zeros(B, T)
    for b in range(B):
        if b % 2 == 0:
            is_first[b, 0] = 1.0
        e = 2 + b % (T - 3)
        is_last[b, e] = 1.0
        action[b, e] = 0.0
        r_eff[b, e] = r_lane[b, e] = 0.0
        kind = b % 3
        if kind == 0:
            terminated[b, e - 1], r_term[b, e - 1] = 1.0, -40.0
        elif kind == 1:
            terminated[b, e - 1], r_term[b, e - 1] = 1.0, 10.0
        else:
            truncated[b, e - 1] = 1.0
        if e + 1 < T:
            is_first[b, e + 1] = 1.0
    batch = SequenceBatch(image=image, vector=vector, action=action, r_eff=r_eff, r_lane=r_lane, r_term=r_term,
                          terminated=terminated, truncated=truncated, is_first=is_first, is_last=is_last)
    batch.validate()
    return batch


def tiny_world_model_config():
    """The world model at test sizes (seconds on CPU); same fields as the paper preset."""
    from dreamer_sac.world_model.config import WorldModelConfig

    return WorldModelConfig(cnn_depth=4, mlp_units=32, mlp_layers=1, deter=32, stoch=4, classes=4, hidden=32,
                            reward_bins=31, decoder_proj="bottleneck")


class Killed(BaseException):
    """Stands in for SIGKILL: not an Exception, so nothing on the way up handles it."""


def train_killed_after_checkpoint(monkeypatch, train, step: int) -> None:
    """Run ``train()`` with the trainer dying (``Killed``) right after its checkpoint at env ``step``,
    then restore the trainer, so that a ``--resume`` can follow."""
    import pytest

    from dreamer_sac.training import loop

    original = loop.Trainer._checkpoint

    def checkpoint_then_die(self):
        path = original(self)
        if self.counters["step"] == step:
            raise Killed()
        return path

    monkeypatch.setattr(loop.Trainer, "_checkpoint", checkpoint_then_die)
    with pytest.raises(Killed):
        train()
    monkeypatch.setattr(loop.Trainer, "_checkpoint", original)


def filled_replay(rows: int = 200, seed: int = 0, image=(5, 16, 16), vector_dim: int = 125, action_dim: int = 2):
    """A SequenceReplay of ``rows`` random rows (one random_sequence_batch stream)."""
    from dreamer_sac.replay import SequenceReplay

    replay = SequenceReplay(rows, image, vector_dim, action_dim, seed=seed)
    batch = random_sequence_batch(1, rows, image, vector_dim, action_dim, seed=seed)
    replay.add_batch(**{k: v[0].numpy() for k, v in batch.as_dict().items()})
    return replay
