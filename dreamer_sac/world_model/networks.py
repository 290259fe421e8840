"""Encoders, decoders and the MLP builder of the world model (paper Sec. 3.1 / "Model Configurations").

Image encoder: 4 x [Conv(k=4, s=2, p=1, no bias) -> LayerNorm over channels -> SiLU], channels
depth * (1, 2, 4, 8), flattened. With padding ``k/2 - 1`` every layer maps H -> floor(H / 2), so
84 -> 42 -> 21 -> 10 -> 5 and 64 -> 32 -> 16 -> 8 -> 4. The decoder mirrors it with transposed
convolutions whose ``output_padding`` (0 or 1) is computed from the encoder's sizes, so it
reproduces exactly the input H x W. Vector encoder: MLP on symlog(vector). Layer layout follows
DreamerV3 (Hafner et al. 2023): bias-free Linear/Conv followed by LayerNorm and SiLU.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import warnings

import torch
import torch.nn as nn
import torch.nn.functional as F

from .distributions import symlog

__all__ = ["MLP", "hidden_layers", "LayerNorm", "ChannelLayerNorm", "set_norm_options", "ImageEncoder", "ImageDecoder", "VectorEncoder",
           "VectorDecoder", "build_observation_encoders", "encode_observation", "preprocess_image", "conv_out_size"]


def preprocess_image(image: torch.Tensor) -> torch.Tensor:
    """uint8 image -> float in [-0.5, 0.5] (``image / 255 - 0.5``)."""
    if image.dtype != torch.uint8:
        raise TypeError(f"image must be uint8 (raw pixels), got {image.dtype}")
    return image.float().div_(255.0).sub_(0.5)


def hidden_layers(in_dim: int, units: int, layers: int, bias: bool) -> List[nn.Module]:
    """The one MLP body of the package: ``layers`` x [Linear -> LayerNorm -> SiLU] (paper "Model
    Configurations"; DreamerV3). ``bias`` selects the Linear's bias: False in the world model
    (:class:`MLP`, DreamerV3's bias-free layers before a LayerNorm), True in the actor-critics
    (``agents.sac.mlp``). Two wrappers keep their parameter layouts (and so old checkpoints and the
    random-number order of initialisation): :class:`MLP` (``hidden.*`` / ``out.*``, bias-free,
    float32 output) and ``agents.sac.mlp`` (a flat ``nn.Sequential`` ``0.*, 1.*, ...`` with biases,
    whose first Linear ``TwinCritic._q_split`` reads)."""
    mods: List[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, units, bias=bias), LayerNorm(units), nn.SiLU()]
        d = units
    return mods


class MLP(nn.Module):
    """``layers`` x [Linear(no bias) -> LayerNorm -> SiLU] (:func:`hidden_layers`), then an optional output Linear.

    ``out_init='zero'`` zero-initialises the output layer (DreamerV3 does this for the reward
    and critic heads so that early predictions are 0).
    """

    def __init__(self, in_dim: int, out_dim: Optional[int], units: int, layers: int, out_init: str = "default"):
        super().__init__()
        self.hidden = nn.Sequential(*hidden_layers(in_dim, units, layers, bias=False))
        d = units if layers > 0 else in_dim
        self.out: Optional[nn.Linear] = None
        if out_dim is not None:
            self.out = nn.Linear(d, out_dim)
            if out_init == "zero":
                nn.init.zeros_(self.out.weight)
                nn.init.zeros_(self.out.bias)
            elif out_init != "default":
                raise ValueError(f"out_init must be 'default' or 'zero', got {out_init!r}")
        self.in_dim, self.out_dim = in_dim, (out_dim if out_dim is not None else d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.hidden(x)
        if self.out is None:
            return x
        # under bf16 autocast the output Linear computes in bf16; what leaves the MLP (logits,
        # predictions, statistics) is float32, so the loss and distribution math runs in float32
        y = self.out(x)
        return y if y.dtype == torch.float32 else y.float()


class LayerNorm(nn.LayerNorm):
    """``nn.LayerNorm`` (same parameters and state-dict keys) that computes in float32 under
    mixed precision: a bf16 input is cast up, normalised with the float32 weight and bias, and the
    output cast back to bf16, so the statistics and the weight/bias gradients accumulate in float32.

    Why (issue 15): torch's CPU ``layer_norm`` on a bf16 input (what autocast hands it) sums the
    weight and bias gradients over the rows in bf16. Measured against float64 on the same bf16
    inputs (torch 2.13; ``benchmarks/layer_norm_bf16.py``): max relative error of the bias gradient
    2% at 256 rows x 128, 5% at 4,096 x 16, 23% at 65,536 x 16 and 34% at 262,144 x 16 (the first
    channel LayerNorm of the ``cpu`` preset's encoder: 256 images x 32 x 32 pixels x 16 channels)
    with 2 threads, 99% there with one thread; this path: 1e-7 to 7e-6. The input gradient is the
    same either way (0.2-0.3%, bf16 rounding). ``world_model.norm_precision``: 'auto' (default)
    = this on CPU, torch's kernel on CUDA (whose layer_norm accumulates them in float32); 'fp32' =
    this everywhere; 'autocast' = torch's kernel everywhere, as runs saved before this path trained.
    A float32 (or float64) input takes ``nn.LayerNorm``'s path unchanged."""

    fp32: bool = True  # world_model.norm_precision != "autocast" (set_norm_options)
    # norm_precision == "auto": float32 inside only on CPU; CUDA's layer_norm kernels already
    # accumulate the weight/bias gradients of bf16 inputs in float32 (torch's acc_type)
    auto: bool = True

    def fp32_inside(self, dtype: torch.dtype, device_type: str) -> bool:
        """Whether an input of ``dtype`` on ``device_type`` is normalised in float32 here."""
        return self.fp32 and dtype in _LOW_PRECISION and not (self.auto and device_type != "cpu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.fp32_inside(x.dtype, x.device.type):  # float32 / float64 / CUDA (auto): nn.LayerNorm as it is
            return super().forward(x)
        return _layer_norm_fp32(x, self.weight, self.bias, self.eps, self.normalized_shape)


_LOW_PRECISION = (torch.bfloat16, torch.float16)


def _layer_norm_fp32(x: torch.Tensor, weight, bias, eps: float, shape) -> torch.Tensor:
    with torch.autocast(device_type=x.device.type, enabled=False):
        y = F.layer_norm(x.float(), shape, weight, bias, eps)
    return y.to(x.dtype)


def _channel_layer_norm_fp32(x: torch.Tensor, weight, bias, eps: float) -> torch.Tensor:
    """(N, C, H, W) -> LayerNorm over C at every pixel, float32 inside, the input's dtype out."""
    return _layer_norm_fp32(x.permute(0, 2, 3, 1), weight, bias, eps, (x.shape[1],)).permute(0, 3, 1, 2)


_COMPILED_CHANNEL_NORM = None  # torch.compile(_channel_layer_norm_fp32), built on first use


def _compiled_channel_norm():
    global _COMPILED_CHANNEL_NORM
    if _COMPILED_CHANNEL_NORM is None:
        _COMPILED_CHANNEL_NORM = torch.compile(_channel_layer_norm_fp32, dynamic=False)
    return _COMPILED_CHANNEL_NORM


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channel dim of an NCHW tensor (each pixel normalised independently).

    ``compiled = True`` (``world_model.compile_channel_norm``): while gradients are recorded
    (training), the float32 channel norm runs as one ``torch.compile``'d kernel per input shape:
    the same math as :class:`LayerNorm`'s float32 path, fused (forward and backward each one pass
    instead of torch's per-pixel kernels over 16-64 channels). Without gradients (acting,
    evaluation) and where compiling fails (a warning, then the eager path for the rest of the
    process) it is the eager module."""

    compiled: bool = False

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.norm = LayerNorm(channels, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        global _COMPILE_FAILED
        if self.compiled and not _COMPILE_FAILED and torch.is_grad_enabled() and x.dtype != torch.float64 and \
                (x.dtype not in _LOW_PRECISION or self.norm.fp32_inside(x.dtype, x.device.type)):
            try:
                return _compiled_channel_norm()(x, self.norm.weight, self.norm.bias, self.norm.eps)
            except Exception as exc:  # no C++ compiler, an unsupported backend, ...: run eagerly
                _COMPILE_FAILED = True
                warnings.warn(f"world_model.compile_channel_norm: torch.compile failed ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''}); the channel LayerNorms run "
                              f"eagerly for the rest of this process", RuntimeWarning, stacklevel=2)
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


_COMPILE_FAILED = False


def set_norm_options(module: nn.Module, norm_precision: str = "auto", compiled: bool = False) -> None:
    """``world_model.norm_precision`` ('auto' | 'fp32' | 'autocast') and ``compile_channel_norm`` on
    every :class:`LayerNorm` (fp32 = not 'autocast', auto = 'auto') and :class:`ChannelLayerNorm`."""
    if norm_precision not in ("auto", "fp32", "autocast"):
        raise ValueError(f"norm_precision must be 'auto', 'fp32' or 'autocast', got {norm_precision!r}")
    for m in module.modules():
        if isinstance(m, LayerNorm):
            m.fp32, m.auto = norm_precision != "autocast", norm_precision == "auto"
        elif isinstance(m, ChannelLayerNorm):
            m.compiled = bool(compiled)


def conv_out_size(size: int, kernel: int, stride: int = 2, padding: int = 1) -> int:
    return (size + 2 * padding - kernel) // stride + 1


def _flatten_lead(x: torch.Tensor, keep: int) -> Tuple[torch.Tensor, Tuple[int, ...]]:
    """Merge all leading dims except the last ``keep`` into one batch dim."""
    lead = tuple(x.shape[: x.dim() - keep])
    return x.reshape(-1, *x.shape[x.dim() - keep:]), lead


class ImageEncoder(nn.Module):
    """(..., C, H, W) float in [-0.5, 0.5] -> (..., out_dim) with out_dim = 8*depth * H4 * W4."""

    def __init__(self, image_shape: Sequence[int], depth: int = 32, kernel: int = 4):
        super().__init__()
        C, H, W = (int(v) for v in image_shape)
        self.image_shape = (C, H, W)
        pad = kernel // 2 - 1
        chans = [C] + [depth * m for m in (1, 2, 4, 8)]
        sizes = [(H, W)]
        layers: List[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(cin, cout, kernel, stride=2, padding=pad, bias=False), ChannelLayerNorm(cout), nn.SiLU()]
            h, w = sizes[-1]
            sizes.append((conv_out_size(h, kernel, 2, pad), conv_out_size(w, kernel, 2, pad)))
        if min(sizes[-1]) < 1:
            raise ValueError(f"image {H}x{W} is too small for 4 stride-2 convs (sizes {sizes})")
        self.convs = nn.Sequential(*layers)
        self.sizes: Tuple[Tuple[int, int], ...] = tuple(sizes)  # spatial size after each layer (input first)
        self.channels: Tuple[int, ...] = tuple(chans)
        self.out_dim = chans[-1] * sizes[-1][0] * sizes[-1][1]

    # feed the convs channels-last (NHWC) tensors: see benchmarks/README.md for the measured effect
    channels_last: bool = True
    # without autograd (acting): reuse channels-last copies of the conv weights instead of
    # letting every call convert them (most of the conv time for one image)
    cache_inference_weights: bool = True

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x, lead = _flatten_lead(image, 3)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
            if self.cache_inference_weights and not torch.is_grad_enabled():
                for layer in self.convs:
                    if isinstance(layer, nn.Conv2d):
                        x = torch.nn.functional.conv2d(x, self._inference_weight(layer), layer.bias, layer.stride,
                                                       layer.padding, layer.dilation, layer.groups)
                    else:
                        x = layer(x)
                return x.reshape(*lead, self.out_dim)
        return self.convs(x).reshape(*lead, self.out_dim)

    def _inference_weight(self, conv: nn.Conv2d) -> torch.Tensor:
        """Channels-last copy of ``conv.weight``, refreshed whenever the weight changed (its
        version counter moves with every in-place update: optimiser steps, load_state_dict).
        Under bf16 autocast the copy is kept in bf16 (autocast would otherwise cast it per call)."""
        w = conv.weight
        dtype = w.dtype
        if torch.is_autocast_enabled(w.device.type):
            dtype = torch.get_autocast_dtype(w.device.type)
        key = (w._version, w.data_ptr(), w.device, dtype)
        cache = self.__dict__.setdefault("_weight_cache", {})
        hit = cache.get(id(conv))
        if hit is None or hit[0] != key:
            hit = (key, w.detach().to(dtype).contiguous(memory_format=torch.channels_last))
            cache[id(conv)] = hit
        return hit[1]


class ImageDecoder(nn.Module):
    """(..., feature_dim) -> (..., C, H, W) mean image in the [-0.5, 0.5] scaled space.

    Mirrors ``encoder``: project to the encoder's last map (8*depth, H4, W4), then 3 x
    [ConvTranspose(k=4, s=2, p=1) -> LayerNorm over channels -> SiLU] and an output
    ConvTranspose to C channels. ``output_padding`` of each layer is ``target - 2 * input``
    (0 or 1) so each layer lands exactly on the encoder's size at that depth. ``depth`` (the
    config's ``world_model.decoder_depth``) gives the decoder its own channels, depth*(8, 4, 2, 1);
    None mirrors the encoder's. The spatial sizes are always the encoder's.
    """

    def __init__(self, feature_dim: int, encoder: ImageEncoder, kernel: int = 4, proj: str = "full", proj_units: int = 256,
                 depth: Optional[int] = None):
        super().__init__()
        depth = encoder.channels[1] if depth is None else int(depth)  # None: the encoder's base depth
        chans = [depth * m for m in (8, 4, 2, 1)] + [encoder.channels[0]]  # 8d, 4d, 2d, d, C
        sizes = list(encoder.sizes)[::-1]  # smallest first, ..., (H, W)
        pad = kernel // 2 - 1
        self.first_shape = (chans[0], sizes[0][0], sizes[0][1])
        n_first = chans[0] * sizes[0][0] * sizes[0][1]
        if proj == "full":
            self.proj = nn.Linear(feature_dim, n_first)
        elif proj == "bottleneck":
            self.proj = nn.Sequential(nn.Linear(feature_dim, proj_units, bias=False), LayerNorm(proj_units), nn.SiLU(),
                                      nn.Linear(proj_units, n_first))
        else:
            raise ValueError(f"decoder_proj must be 'full' or 'bottleneck', got {proj!r}")
        layers: List[nn.Module] = []
        n = len(chans) - 1
        for i, (cin, cout) in enumerate(zip(chans[:-1], chans[1:])):
            (hi, wi), (ho, wo) = sizes[i], sizes[i + 1]
            base_h = (hi - 1) * 2 - 2 * pad + kernel
            base_w = (wi - 1) * 2 - 2 * pad + kernel
            op = (ho - base_h, wo - base_w)
            assert all(0 <= o < 2 for o in op), f"cannot mirror encoder sizes {sizes} (output_padding {op})"
            last = i == n - 1
            layers.append(nn.ConvTranspose2d(cin, cout, kernel, stride=2, padding=pad, output_padding=op, bias=last))
            if not last:
                layers += [ChannelLayerNorm(cout), nn.SiLU()]
        self.deconvs = nn.Sequential(*layers)
        self.image_shape = encoder.image_shape

    channels_last: bool = True  # as ImageEncoder.channels_last

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        x, lead = _flatten_lead(feature, 1)
        x = self.proj(x).reshape(-1, *self.first_shape)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        out = self.deconvs(x).reshape(*lead, *self.image_shape)
        return out if out.dtype == torch.float32 else out.float()  # float32 out of bf16 autocast


class VectorEncoder(nn.Module):
    """MLP on symlog(vector): (..., V) -> (..., units)."""

    def __init__(self, vector_dim: int, units: int = 256, layers: int = 2):
        super().__init__()
        self.mlp = MLP(vector_dim, None, units, layers)
        self.out_dim = self.mlp.out_dim

    def forward(self, vector: torch.Tensor) -> torch.Tensor:
        return self.mlp(symlog(vector))


class VectorDecoder(nn.Module):
    """MLP: (..., feature_dim) -> (..., V) prediction of symlog(vector)."""

    def __init__(self, feature_dim: int, vector_dim: int, units: int = 256, layers: int = 2):
        super().__init__()
        self.mlp = MLP(feature_dim, vector_dim, units, layers)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.mlp(feature)


def build_observation_encoders(cfg, image_shape: Sequence[int], vector_dim: int) -> Tuple[ImageEncoder, VectorEncoder]:
    """The observation encoder of paper Sec. 3.1 from a :class:`WorldModelConfig`: the CNN on the
    image and the MLP on symlog(vector). The one constructor for the world model and for the
    model-free baselines' ``ObservationEncoder`` (same architecture at every config)."""
    return (ImageEncoder(tuple(int(v) for v in image_shape), cfg.cnn_depth, cfg.cnn_kernel),
            VectorEncoder(int(vector_dim), cfg.mlp_units, cfg.mlp_layers))


def encode_observation(image_encoder: ImageEncoder, vector_encoder: VectorEncoder, image: torch.Tensor,
                       vector: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``e = concat(CNN(image / 255 - 0.5), MLP(symlog(vector)))`` (paper Sec. 3.1) for uint8
    ``image`` (..., C, H, W) and ``vector`` (..., V), moved to ``device``."""
    img = preprocess_image(image.to(device, non_blocking=True))
    return torch.cat([image_encoder(img), vector_encoder(vector.to(device, torch.float32))], -1)
