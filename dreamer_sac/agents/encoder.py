"""The observation encoder shared by the model-free baselines (SAC, PPO).

It is built and applied by the same two functions as the world model's own encoder
(:func:`~dreamer_sac.world_model.networks.build_observation_encoders` and
:func:`~dreamer_sac.world_model.networks.encode_observation`, used by ``WorldModel.__init__`` /
``WorldModel.encode``), so at any config the four algorithms see the
observation through the same architecture with the same parameter count (paper Sec. 4.2, "same
network capacity"; checked by ``tests/test_capacity.py``)::

    e_t = concat(CNN(image_t / 255 - 0.5), MLP(symlog(vector_t)))      (paper Sec. 3.1)
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.networks import build_observation_encoders, encode_observation

__all__ = ["ObservationEncoder"]


class ObservationEncoder(nn.Module):
    """uint8 image (..., C, H, W) and vector (..., V) -> embedding (..., embed_dim).

    ``embed_dim`` equals the world model's ``embed_dim`` for the same ``wm_cfg`` and shapes. The
    attribute names ``image_encoder`` / ``vector_encoder`` match the world model's.
    """

    def __init__(self, wm_cfg: WorldModelConfig, image_shape: Sequence[int], vector_dim: int):
        super().__init__()
        wm_cfg.validate()
        self.image_shape = tuple(int(v) for v in image_shape)
        self.vector_dim = int(vector_dim)
        # the same constructor as WorldModel.__init__
        self.image_encoder, self.vector_encoder = build_observation_encoders(wm_cfg, self.image_shape, self.vector_dim)
        self.embed_dim = self.image_encoder.out_dim + self.vector_encoder.out_dim

    def forward(self, image: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        assert tuple(image.shape[-3:]) == self.image_shape, f"image {tuple(image.shape)} vs (..., {self.image_shape})"
        assert vector.shape[-1] == self.vector_dim, f"vector {tuple(vector.shape)} vs (..., {self.vector_dim})"
        return encode_observation(self.image_encoder, self.vector_encoder, image, vector,
                                  next(self.parameters()).device)
