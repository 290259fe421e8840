"""Issue 12, cause 4: ``world_model.decoder_depth`` gives the image decoder its own channels
(default 0: the encoder's depth, mirrored, as before)."""

from __future__ import annotations

import pytest
import torch

from dreamer_sac.config import ConfigError
from dreamer_sac.presets import config_from_dict, resolve
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.networks import ImageDecoder, ImageEncoder


def convt_channels(decoder):
    return [(m.in_channels, m.out_channels) for m in decoder.deconvs if isinstance(m, torch.nn.ConvTranspose2d)]


@pytest.mark.parametrize("shape", [(5, 48, 48), (5, 64, 64), (5, 37, 50)])
def test_decoder_depth_sets_the_channels_and_keeps_the_encoders_sizes(shape):
    enc = ImageEncoder(shape, depth=16)
    mirrored = ImageDecoder(384, enc, proj="bottleneck", proj_units=128)
    half = ImageDecoder(384, enc, proj="bottleneck", proj_units=128, depth=8)
    assert convt_channels(mirrored) == [(128, 64), (64, 32), (32, 16), (16, 5)]
    assert convt_channels(half) == [(64, 32), (32, 16), (16, 8), (8, 5)]
    assert half.first_shape == (64, *enc.sizes[-1])
    feature = torch.randn(3, 2, 384)
    assert half(feature).shape == mirrored(feature).shape == (3, 2, *shape)
    # the transposed convs' weights: in * out * k^2 (+ the output layer's bias), a quarter at half depth
    conv = lambda d: sum(m.weight.numel() for m in d.deconvs if isinstance(m, torch.nn.ConvTranspose2d))
    assert conv(mirrored) == 16 * (128 * 64 + 64 * 32 + 32 * 16 + 16 * 5)
    assert conv(half) == 16 * (64 * 32 + 32 * 16 + 16 * 8 + 8 * 5)


def test_decoder_depth_reaches_the_world_model_and_defaults_to_the_encoders():
    from dreamer_sac.agents import make_agent

    cfg = resolve("dreamer-sac", "debug")
    assert cfg.world_model.decoder_depth == 0
    a = make_agent(cfg, torch.device("cpu")).world_model
    cfg2 = resolve("dreamer-sac", "debug", [f"world_model.decoder_depth={2 * cfg.world_model.cnn_depth}"])
    b = make_agent(cfg2, torch.device("cpu")).world_model
    d = cfg.world_model.cnn_depth
    assert convt_channels(a.image_decoder)[0] == (8 * d, 4 * d)
    assert convt_channels(b.image_decoder)[0] == (16 * d, 8 * d)
    # the encoder is untouched by the decoder's depth
    assert [p.shape for p in a.image_encoder.parameters()] == [p.shape for p in b.image_encoder.parameters()]
    # old run configs (no field) load with 0, the mirrored decoder they trained
    data = cfg.to_dict()
    del data["world_model"]["decoder_depth"]
    assert config_from_dict(data).world_model.decoder_depth == 0


def test_decoder_depth_rejects_a_negative_value():
    with pytest.raises(ConfigError, match="decoder_depth"):
        WorldModelConfig(decoder_depth=-1).validate()
