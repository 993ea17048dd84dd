"""Networks of the agents: observation encoders, the tanh-Gaussian actor, fused twin critics.

Pixel observations arrive as `dexsac.observations.to_tensor` makes them: uint8 (B, C, H, W)
with channels-last strides. State observations are float32 vectors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

import dexsac.agents.kernels as kernels
from dexsac.observations import observation_layout

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_HALF_LOG_STD_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, norm=None) -> nn.Sequential:
    """Linear -> ReLU blocks of the given widths, then a linear output layer.

    `norm` (width -> module, e.g. a BatchRenorm factory) puts a normalisation layer before every
    Linear, the input's included, as CrossQ's networks do: norm, Linear, ReLU, ..., norm, Linear.
    """
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [*([norm(in_dim)] if norm else []), nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers += [*([norm(in_dim)] if norm else []), nn.Linear(in_dim, out_dim)]
    return nn.Sequential(*layers)


class BatchRenorm(nn.Module):
    """Batch Renormalization (Ioffe, NeurIPS 2017) of (N, C) or (N, C, L) inputs, per channel C, as CrossQ uses it.

    Training mode normalises with the batch's mean and (biased) variance and moves the running
    statistics towards them by `momentum`: for the first `warmup_steps` training batches this is
    nn.BatchNorm1d. After them it renormalises, (x - mean_B) / std_B * r + d with r = std_B / std_run
    clipped to [1/r_max, r_max] and d = (mean_B - mean_run) / std_run clipped to [-d_max, d_max], r
    and d constants in the gradient: the running-statistics normalisation wherever the clips do not
    bind (sb3-contrib's CrossQ: r_max 3, d_max 5 after the warm-up). Eval mode normalises with the
    running statistics and leaves them alone. Both phases run ATen's fused batch_norm kernel: the
    renormalisation is batch normalisation with affine weight w r and bias b + w d.
    """

    def __init__(self, num_features: int, momentum: float = 0.01, eps: float = 1e-3, warmup_steps: int = 100_000,
                 r_max: float = 3.0, d_max: float = 5.0):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))
        self.num_features = num_features
        self.momentum, self.eps, self.warmup_steps = momentum, eps, warmup_steps
        self.r_max, self.d_max = r_max, d_max

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        weight, bias = self.weight, self.bias
        if self.training:
            if int(self.num_batches_tracked) >= self.warmup_steps:
                with torch.no_grad():  # r and d: constants in the gradient
                    var, mean = torch.var_mean(x, dim=[0, *range(2, x.dim())], correction=0)
                    inv_running_std = (self.running_var + self.eps).rsqrt()
                    r = ((var + self.eps).sqrt() * inv_running_std).clamp_(1.0 / self.r_max, self.r_max)
                    d = ((mean - self.running_mean) * inv_running_std).clamp_(-self.d_max, self.d_max)
                weight, bias = weight * r, torch.addcmul(bias, weight, d)
            self.num_batches_tracked.add_(1)
        return F.batch_norm(x, self.running_mean, self.running_var, weight, bias, self.training, self.momentum,
                            self.eps)

    def extra_repr(self) -> str:
        return f"{self.num_features}, momentum={self.momentum}, warmup_steps={self.warmup_steps}"


def batch_renorm_layers(module: nn.Module) -> list[BatchRenorm]:
    """The module's BatchRenorm layers (their mode is switched without walking the whole module tree)."""
    return [m for m in module.modules() if isinstance(m, BatchRenorm)]


def hidden_autocast(device: torch.device, bf16: bool):
    """bfloat16 autocast over hidden layers, so that outputs and losses stay float32.

    Matmuls then run at the bf16 rate (on CPUs with AVX512-BF16 or AMX, and on GPUs) while
    weights, gradients and optimiser state stay float32.
    """
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)


# ----------------------------------------------------------------------------- pixels


def preprocess_pixels(pixels: torch.Tensor) -> torch.Tensor:
    """uint8 [0, 255] -> float [-0.5, 0.5] (DrQ-v2's obs / 255 - 0.5); the memory layout is kept."""
    return pixels.float().div_(255.0).sub_(0.5)


def random_shift(pixels: torch.Tensor, pad: int = 4, generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's augmentation: each image moved by its own random offset of up to `pad` pixels, edges replicated.

    (B, C, H, W) of any dtype in and out (channels-last memory out).
    """
    if pad <= 0:
        return pixels
    shift = torch.randint(0, 2 * pad + 1, (pixels.shape[0], 2), device=pixels.device, generator=generator) - pad
    return kernels.shift_images(pixels, shift, pad)


# RGB -> YIQ (NTSC): Y is the luma (the grey weights of torchvision's rgb_to_grayscale), I and Q the chroma.
_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_INV = torch.linalg.inv(_YIQ)


def colour_jitter(pixels: torch.Tensor, brightness, contrast, saturation, hue) -> torch.Tensor:
    """Image i's colours under its own factors: brightness, contrast, saturation (1: unchanged), hue (turns).

    The order and the first three are torchvision's ColorJitter; hue turns the chroma about the grey
    axis in YIQ, a linear stand-in for its HSV shift. All four are one 3x3 matrix and an offset per
    image, clamped once at the end. (B, 3F, H, W) uint8 (F frames of RGB, each frame its image's
    factors) in, the same out (channels-last memory).
    """
    b, c, h, w = pixels.shape
    x = pixels.permute(0, 2, 3, 1).reshape(b, h * w * (c // 3), 3).float()
    grey = _YIQ[0].to(x.device)
    mean_grey = x.view(b, h * w, c // 3, 3).mean(dim=1) @ grey  # (B, F): contrast blends towards it
    eye = torch.eye(3, device=x.device)
    # Row-vector matrices (x @ M): saturation blends towards the pixel's grey, hue turns I and Q.
    sat = saturation.view(b, 1, 1)
    m = sat * eye + (1 - sat) * grey.view(1, 3, 1)
    cos, sin = torch.cos(2 * math.pi * hue), torch.sin(2 * math.pi * hue)
    turn = torch.zeros(b, 3, 3, device=x.device)
    turn[:, 0, 0] = 1
    turn[:, 1, 1], turn[:, 1, 2], turn[:, 2, 1], turn[:, 2, 2] = cos, -sin, sin, cos
    to_yiq, from_yiq = _YIQ.T.to(x.device), _YIQ_INV.T.to(x.device)
    m = (brightness * contrast).view(b, 1, 1) * (m @ to_yiq @ turn.transpose(1, 2) @ from_yiq)
    # Grey is a fixed point of saturation and hue, so contrast's offset passes through them unchanged.
    offset = ((1 - contrast) * brightness).view(b, 1) * mean_grey  # (B, F)
    y = torch.bmm(x, m).view(b, h * w, c // 3, 3).add_(offset.view(b, 1, -1, 1))
    out = y.add_(0.5).clamp_(0, 255).to(torch.uint8).view(b, h, w, c)  # + 0.5, truncated: rounded
    return out.permute(0, 3, 1, 2)


def random_colour(pixels: torch.Tensor, strength: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Colour augmentation: brightness, contrast and saturation x U(1 - s, 1 + s), hue by U(-s/2, s/2) turns, per image.

    torchvision's ColorJitter(s, s, s, s / 2), but drawn per image in one batched op (v2 draws once per call).
    """
    if strength <= 0:
        return pixels
    u = torch.rand(4, pixels.shape[0], device=pixels.device, generator=generator) * 2 - 1
    return colour_jitter(pixels, 1 + strength * u[0], 1 + strength * u[1], 1 + strength * u[2], strength / 2 * u[3])


class MaxPool2x2(nn.Module):
    """2x2 max-pool, stride 2 (odd edges dropped), as nn.MaxPool2d(2) computes it."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return kernels.max_pool_2x2(x)


class StridedConv2d(nn.Conv2d):
    """nn.Conv2d through `kernels.conv2d` (a faster input gradient on CPU at few filters)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.groups != 1 or self.dilation != (1, 1) or self.padding_mode != "zeros" or isinstance(self.padding, str):
            return super().forward(x)
        return kernels.conv2d(x, self.weight, self.bias, self.stride, self.padding)


# Filters per conv layer of each preset (the paper's four for the CPU presets).
PRESET_FILTERS = {"compact": 4, "paper": 4, "drq": 32}
# From this image side up the compact preset takes more filters: 4 were too few at DMC's 84x84.
LARGE_IMAGE, LARGE_IMAGE_FILTERS = 64, 16


def preset_filters(encoder: str, filters: int | None, image_size: int | None = None) -> int | None:
    """`filters`, or the preset's count for this image side where None (None for an unknown preset)."""
    if filters is not None:
        return filters
    if encoder == "compact" and image_size is not None and image_size >= LARGE_IMAGE:
        return LARGE_IMAGE_FILTERS
    return PRESET_FILTERS.get(encoder)


class PaperEncoder(nn.Module):
    """The SAC paper's image encoder: two 3x3 SAME convs, each followed by 2x2 max-pool (32x32 -> 4 x 8 x 8)."""

    def __init__(self, in_channels: int, image_size: int, filters: int = PRESET_FILTERS["paper"]):
        super().__init__()
        # max-pool before ReLU: the same function (ReLU is monotonic), with a quarter of the ReLU work.
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, filters, 3, padding=1),
            MaxPool2x2(),
            nn.ReLU(),
            nn.Conv2d(filters, filters, 3, padding=1),
            MaxPool2x2(),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.repr_dim = filters * (image_size // 4) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)


class CompactEncoder(nn.Module):
    """The CPU preset: the paper's scale (two 3x3 convs, a few filters), each conv strided by 2 instead of pooled.

    DrQ's first layer strides the same way: the first conv computes a quarter of the
    outputs, and no pooling pass remains. 32x32 -> 16x16 -> 8x8 x filters.
    """

    def __init__(self, in_channels: int, image_size: int, filters: int = PRESET_FILTERS["compact"]):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, filters, 3, stride=2, padding=1),
            nn.ReLU(),
            StridedConv2d(filters, filters, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        side = (image_size + 1) // 2
        self.repr_dim = filters * ((side + 1) // 2) ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)


class DrQEncoder(nn.Module):
    """DrQ-v2's encoder (84x84 frame stacks, for GPUs): 3x3 filters, stride 2 then three of stride 1."""

    def __init__(self, in_channels: int, image_size: int, filters: int = PRESET_FILTERS["drq"]):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, filters, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1),
            nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1),
            nn.ReLU(),
            nn.Conv2d(filters, filters, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        side = (image_size - 3) // 2 + 1 - 6
        self.repr_dim = filters * side**2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x)


CONV_ENCODERS = {"compact": CompactEncoder, "paper": PaperEncoder, "drq": DrQEncoder}


class ObservationEncoder(nn.Module):
    """Observation -> feature vector.

    - Box: the float vector, flattened (no parameters).
    - Dict {"pixels", optional "proprio"}: conv net on obs/255 - 0.5, then (if `feature_dim`)
      Linear -> LayerNorm -> tanh as in SAC-AE (`trunk`), then proprio appended. `bf16`: convs and
      projection under bfloat16 autocast; the features are float32.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        encoder: str = "compact",
        feature_dim: int = 50,
        filters: int | None = None,
        bf16: bool = False,
    ):
        super().__init__()
        layout = observation_layout(observation_space)
        self.bf16 = bf16
        self.pixels = layout.pixels is not None
        if not self.pixels:
            self.out_dim = int(math.prod(layout.vector_shape))
            return
        if encoder not in CONV_ENCODERS:
            raise ValueError(f"unknown encoder {encoder!r}; choose one of {', '.join(CONV_ENCODERS)}")
        h, _, c = layout.pixels
        self.conv = CONV_ENCODERS[encoder](c, h, preset_filters(encoder, filters, h))
        # NHWC: CPU conv and pool kernels run several times faster on it.
        self.conv.to(memory_format=torch.channels_last)
        dim = self.conv.repr_dim
        self.project = trunk(dim, feature_dim)
        dim = feature_dim or dim
        self.proprio_dim = int(math.prod(layout.vector_shape)) if layout.vector_key == "proprio" else 0
        self.out_dim = dim + self.proprio_dim

    def forward(self, obs: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        return self.encode(obs)[0]

    def encode(self, obs, head: nn.Module | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The features, and a second head's: `head` over the detached conv output (an actor's own
        trunk), or the features detached where `head` is None or the observation has no pixels."""
        if not self.pixels:
            features = obs.float().flatten(1)
            return features, features.detach()
        # .contiguous is a no-op for to_tensor's batches; .float() keeps the layout.
        pixels = preprocess_pixels(obs["pixels"].contiguous(memory_format=torch.channels_last))
        with hidden_autocast(pixels.device, self.bf16):  # convs and projection; LayerNorm runs in float32
            conv = self.conv(pixels)
            features = self.project(conv).float()
            second = features.detach() if head is None else head(conv.detach()).float()
        if self.proprio_dim:
            proprio = obs["proprio"].float().flatten(1)
            features, second = torch.cat([features, proprio], dim=1), torch.cat([second, proprio], dim=1)
        return features, second


def trunk(in_dim: int, feature_dim: int) -> nn.Module:
    """SAC-AE's projection of conv features: Linear -> LayerNorm -> tanh; the identity where `feature_dim` is 0."""
    if not feature_dim:
        return nn.Identity()
    return nn.Sequential(nn.Linear(in_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


# ----------------------------------------------------------------------------- actor


def tanh_gaussian_log_prob(pre_tanh: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log pi(a) for a = tanh(u), u ~ N(mean, std): the Gaussian density minus log|da/du|, summed over dims.

    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)): exact, and finite where tanh saturates.
    """
    gaussian = -0.5 * ((pre_tanh - mean) / log_std.exp()).pow(2) - log_std - _HALF_LOG_2PI
    log_det_jacobian = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (gaussian - log_det_jacobian).sum(-1)


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy; log-std soft-clamped into [LOG_STD_MIN, LOG_STD_MAX].

    `bf16`: hidden layers under bfloat16 autocast; the output layer is float32. `norm`: a
    normalisation layer before every Linear (see `mlp`; CrossQ's BatchRenorm).
    """

    def __init__(self, in_dim: int, action_dim: int, hidden: Sequence[int] = (256, 256), bf16: bool = False,
                 norm=None):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * action_dim, norm)
        self.bf16 = bf16

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        *hidden, output = self.net  # not self.net[:-1]: slicing builds a new Sequential on every call
        h = features
        with hidden_autocast(features.device, self.bf16):
            for layer in hidden:
                h = layer(h)
        mean, raw_log_std = output(h.float()).chunk(2, dim=-1)
        # tanh keeps gradients alive at the bounds, where a hard clamp would zero them.
        log_std = (torch.tanh(raw_log_std) * _HALF_LOG_STD_RANGE).add_(LOG_STD_MIN + _HALF_LOG_STD_RANGE)
        return mean, log_std

    def sample(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in (-1, 1) and its log-probability, `tanh_gaussian_log_prob` written with the noise.

        (pre_tanh - mean) / std is the noise drawn, so the Gaussian term is -noise^2 / 2 - log_std
        - log(2 pi) / 2, and its part in pre_tanh has no gradient through the reparameterisation:
        the same values and gradients in half the operations.
        """
        mean, log_std = self(features)
        noise = torch.randn_like(mean)
        pre_tanh = torch.addcmul(mean, log_std.exp(), noise)
        # Per dimension: Gaussian term minus log|d tanh/du| = 2 (log 2 - u - softplus(-2u)), constants apart.
        per_dim = (pre_tanh + F.softplus(-2.0 * pre_tanh)).mul_(2.0) - log_std - noise.square().mul_(0.5)
        return torch.tanh(pre_tanh), per_dim.sum(-1).sub_(mean.shape[-1] * (_HALF_LOG_2PI + 2.0 * math.log(2.0)))

    def deterministic(self, features: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(features)[0])


# ----------------------------------------------------------------------------- critics


class TwinQ(nn.Module):
    """`num_q` Q-networks evaluated together, one batched matmul per layer: Q-values of shape (num_q, B).

    Weights are stacked (num_q, in, out) and activations kept as (num_q, B, width), so no
    transposing copies are made; the output layer is a multiply-and-sum per row. Each
    network is initialised like nn.Linear. `bf16`: hidden layers under bfloat16 autocast;
    the Q-values are float32. `batch_renorm` (BatchRenorm's keyword arguments): CrossQ's
    critics, a BatchRenorm with per-critic statistics before every layer, the input's included.
    """

    def __init__(self, in_dim: int, hidden: Sequence[int] = (256, 256), num_q: int = 2, bf16: bool = False,
                 batch_renorm: dict | None = None):
        super().__init__()
        if not hidden:
            raise ValueError("TwinQ needs at least one hidden layer")
        self.num_q = num_q
        self.bf16 = bf16
        self.norms = None
        if batch_renorm is not None:  # statistics and affine parameters per critic: num_q * width channels
            self.norms = nn.ModuleList(BatchRenorm(num_q * n, **batch_renorm) for n in (in_dim, *hidden))
        self.width0 = hidden[0]
        # The first layer as one (in, num_q * width) matrix, read as (num_q, in, width) through a view.
        self.w0 = nn.Parameter(torch.empty(in_dim, num_q * hidden[0]))
        self.b0 = nn.Parameter(torch.empty(num_q * hidden[0]))
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(hidden, [*hidden[1:], 1]):
            self.weights.append(nn.Parameter(torch.empty(num_q, fan_in, fan_out)))
            self.biases.append(nn.Parameter(torch.empty(num_q, 1, fan_out)))
        self.reset_parameters(in_dim)

    @torch.no_grad()
    def reset_parameters(self, in_dim: int) -> None:
        # nn.Linear's default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases alike.
        bound = 1.0 / math.sqrt(in_dim)
        self.w0.uniform_(-bound, bound)
        self.b0.uniform_(-bound, bound)
        for w, b in zip(self.weights, self.biases):
            bound = 1.0 / math.sqrt(w.shape[1])
            w.uniform_(-bound, bound)
            b.uniform_(-bound, bound)

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([features, action], dim=-1)
        (batch, in_dim), num_q, width = x.shape, self.num_q, self.width0
        *hidden, (w_out, b_out) = zip(self.weights, self.biases)
        w0 = self.w0.view(in_dim, num_q, width).transpose(0, 1)  # (num_q, in, width), a view
        if self.norms is not None:
            return self._forward_normed(x, w0, hidden, w_out, b_out)
        with hidden_autocast(x.device, self.bf16):
            h = torch.baddbmm(self.b0.view(num_q, 1, width), x.expand(num_q, batch, in_dim), w0).relu_()
            for w, b in hidden:
                h = torch.baddbmm(b, h, w).relu_()
        return (h.float() * w_out.transpose(1, 2)).sum(-1) + b_out.view(num_q, 1)

    def _forward_normed(self, x, w0, hidden, w_out, b_out) -> torch.Tensor:
        """CrossQ's critic: BatchRenorm -> Linear -> ReLU per layer, then BatchRenorm -> output.

        Activations are kept transposed, (num_q, width, B): viewed as (1, num_q * width, B) they are
        the (N, C, L) input that ATen's batch-norm kernel reduces along its contiguous axis, with no
        copy. Each layer is then W^T h, the same stored weights read transposed. The norms run in
        float32 (bf16 autocast covers the matmuls).
        """
        num_q, width, n = self.num_q, self.width0, x.shape[0]
        norms = iter(self.norms)
        xt = x.t().unsqueeze(0).expand(num_q, -1, -1).reshape(1, -1, n)  # (1, num_q * in, B)
        h = next(norms)(xt).view(num_q, -1, n)
        with hidden_autocast(x.device, self.bf16):
            h = torch.baddbmm(self.b0.view(num_q, width, 1), w0.transpose(1, 2), h).relu_()
        for (w, b), norm in zip(hidden, norms):
            h = norm(h.float().view(1, -1, n)).view(num_q, -1, n)
            with hidden_autocast(x.device, self.bf16):
                h = torch.baddbmm(b.transpose(1, 2), w.transpose(1, 2), h).relu_()
        h = next(norms)(h.float().view(1, -1, n)).view(num_q, -1, n)
        return (h * w_out).sum(1) + b_out.view(num_q, 1)
