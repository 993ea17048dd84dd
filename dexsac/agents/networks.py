"""Networks for SAC: observation encoders, the tanh-Gaussian actor, fused twin critics.

Pixel observations reach the networks as uint8 tensors of shape (B, 3k, H, W)
laid out channels-last (torch.channels_last), exactly as the replay buffer returns
them: a view of the env's H x W x 3k frames. State observations are float32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_HALF_LOG_STD_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear -> ReLU blocks of the given widths, then a linear output layer."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def hidden_autocast(device: torch.device, bf16: bool):
    """bfloat16 autocast over hidden layers (where it is on), so that outputs and losses stay float32.

    Matmuls then run at the bf16 rate (2x fp32 on CPUs with AVX512-BF16 or AMX, and on GPUs)
    with float32 weights, gradients and optimiser state; the output layer is always float32.
    """
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)


# ----------------------------------------------------------------------------- pixels


def preprocess_pixels(pixels: torch.Tensor) -> torch.Tensor:
    """uint8 [0, 255] -> float [-0.5, 0.5] (DrQ-v2's obs / 255 - 0.5)."""
    return pixels.float().div_(255.0).sub_(0.5)


def random_shift(pixels: torch.Tensor, pad: int = 4, generator: torch.Generator | None = None) -> torch.Tensor:
    """DrQ's augmentation: pad each image by `pad` (replicating edges), crop back at a random offset.

    Works on any dtype (uint8 included) and draws one integer shift per image, so
    every output pixel is an input pixel moved by at most `pad` in each axis.
    Takes and returns (B, C, H, W) with channels-last memory, as the replay buffer hands
    it out. Only the columns are padded; each output row is then one contiguous run
    of W x C values of the padded image (its row clamped, its start shifted), so the
    crop is one index_select of B x H runs, not of B x H x W pixels (3x faster here).
    """
    if pad <= 0:
        return pixels
    b, c, h, w = pixels.shape
    shift = torch.randint(0, 2 * pad + 1, (b, 2), device=pixels.device, generator=generator) - pad
    nhwc = pixels.permute(0, 2, 3, 1)  # a view for channels-last input
    padded_w = w + 2 * pad
    padded = pixels.new_empty(b, h, padded_w, c)
    padded[:, :, pad : pad + w] = nhwc
    # Edge columns by doubling runs of whole columns: a broadcast of one column costs 3x the rest of the shift.
    padded[:, :, pad - 1] = nhwc[:, :, 0]
    padded[:, :, pad + w] = nhwc[:, :, -1]
    done = 1
    while done < pad:
        n = min(done, pad - done)
        padded[:, :, pad - done - n : pad - done] = padded[:, :, pad - done : pad - done + n]
        padded[:, :, pad + w + done : pad + w + done + n] = padded[:, :, pad + w + done - n : pad + w + done]
        done += n
    rows = (torch.arange(h, device=pixels.device) + shift[:, :1]).clamp_(0, h - 1)  # (B, H): edge rows repeat
    # Run k starts at value k x C of the padded memory; output row (i, r) is run (i, rows[i, r], shift + pad).
    runs = padded.as_strided(((padded.numel() - w * c) // c + 1, w * c), (c, 1))
    image = torch.arange(b, device=pixels.device)[:, None] * (h * padded_w)
    start = (image + rows * padded_w + (shift[:, 1:] + pad)).view(-1)
    return runs.index_select(0, start).view(b, h, w, c).permute(0, 3, 1, 2)


class MaxPool2x2(nn.Module):
    """2x2 max-pool, stride 2 (odd edges dropped), as nn.MaxPool2d(2) computes it.

    Without autograd it takes the maximum of four strided views: PyTorch's CPU
    pooling kernel vectorises over channels and is several times slower on the
    few channels of a compact encoder. With autograd it is nn.MaxPool2d, whose
    backward is cheap.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return F.max_pool2d(x, 2)
        h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2
        x = x[..., :h, :w]
        return torch.maximum(
            torch.maximum(x[..., 0::2, 0::2], x[..., 1::2, 0::2]), torch.maximum(x[..., 0::2, 1::2], x[..., 1::2, 1::2])
        )


# Filters per conv layer of each preset (ObservationEncoder's `filters` None). The compact preset had 8
# until 2026-12-13: configs saved before then record None for "the preset's" (see `saved_filters`).
PRESET_FILTERS = {"compact": 4, "paper": 4, "drq": 32}
_PRESET_FILTERS_WHEN_UNRECORDED = PRESET_FILTERS | {"compact": 8}


def preset_filters(encoder: str, filters: int | None) -> int | None:
    """`filters`, or the preset's count where None (None for an unknown preset: ObservationEncoder reports it)."""
    return filters if filters is not None else PRESET_FILTERS.get(encoder)


def saved_filters(encoder: str, filters: int | None) -> int | None:
    """What a saved config's filters meant: a count, or None (written before counts were recorded) = the preset's then."""
    return filters if filters is not None else _PRESET_FILTERS_WHEN_UNRECORDED.get(encoder)


class PaperEncoder(nn.Module):
    """The SAC paper's image encoder: two 3x3 SAME convs, each followed by 2x2 max-pool.

    The paper's four filters: for 32x32 inputs the flattened output is 4 x 8 x 8 = 256 values.
    """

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


# ATen's im2col conv backward: a private op (torch 2.x); without it StridedConv2d is nn.Conv2d.
_IM2COL_CONV_BACKWARD = getattr(getattr(torch.ops.aten, "_slow_conv2d_backward", None), "output_mask", None)


class _ConvWithIm2colInputGrad(torch.autograd.Function):
    """conv2d whose input gradient comes from ATen's im2col kernel; the weight gradient from oneDNN's."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding):
        ctx.save_for_backward(x, weight)
        ctx.stride, ctx.padding = stride, padding
        return F.conv2d(x, weight, bias, stride, padding)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad_x = None
        if ctx.needs_input_grad[0]:
            grad_x = _IM2COL_CONV_BACKWARD(
                grad, x, weight, weight.shape[2:], ctx.stride, ctx.padding, [True, False, False]
            )[0]
        _, grad_w, grad_b = torch.ops.aten.convolution_backward(
            grad, x, weight, [weight.shape[0]], ctx.stride, ctx.padding, [1, 1], False, [0, 0], 1,
            [False, ctx.needs_input_grad[1], ctx.needs_input_grad[2]],
        )
        return grad_x, grad_w, grad_b, None, None


class StridedConv2d(nn.Conv2d):
    """nn.Conv2d, with a faster input gradient on CPU for the compact encoder's strided few-filter conv.

    oneDNN computes that gradient (a transposed conv) 2.3x slower than ATen's im2col kernel
    for 4-8 channels at stride 2 (1.8 against 0.75 ms per 256-image batch on one core; for the
    paper's stride-1 conv and DrQ's 32 filters oneDNN is the faster, so they keep it). Same
    values (float rounding aside); float32 CPU training only, otherwise exactly nn.Conv2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (
            _IM2COL_CONV_BACKWARD is not None and x.requires_grad and x.device.type == "cpu" and x.dtype == torch.float32
            and self.groups == 1 and self.dilation == (1, 1) and self.padding_mode == "zeros"
            and not isinstance(self.padding, str)  # "same"/"valid": F.conv2d's, not the im2col kernel's
            and not torch.is_autocast_enabled("cpu")
        ):
            return super().forward(x)
        return _ConvWithIm2colInputGrad.apply(x, self.weight, self.bias, self.stride, self.padding)


class CompactEncoder(nn.Module):
    """The CPU preset: the paper's scale (32x32 images, two 3x3 convs, a few filters) without pooling.

    Each conv strides by 2 instead of being followed by a 2x2 max-pool (DrQ's first layer
    does the same), so the first conv computes a quarter of the outputs and no pooling
    pass or its backward remain: on a CPU core the paper's encoder costs about three times
    as much per update (benchmarks/sac_throughput.py). 32x32 -> 16x16 -> 8x8 x filters.
    Four filters, the paper's count: SAC and PPO learn the random-angle valve from pixels with
    them as fast as with eight (3 seeds each, BENCHMARKS.md), at less compute per run.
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
    """DrQ-v2's encoder (for 84x84 frame stacks, on GPUs): 32 3x3 filters, stride 2 then three of stride 1."""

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
    """Observation -> feature vector. The one place that knows what an observation looks like.

    - Box: the float vector, flattened (no parameters).
    - Dict {"pixels", optional "proprio"}: conv net (`filters` None: the preset's) on obs/255 - 0.5, then (if
      `feature_dim`) Linear -> LayerNorm -> tanh as in SAC-AE, then proprio appended. `bf16`: convs and
      projection under bfloat16 autocast (see `hidden_autocast`); the features are float32.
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
        self.bf16 = bf16
        self.pixels = isinstance(observation_space, spaces.Dict)
        if not self.pixels:
            if not isinstance(observation_space, spaces.Box):
                raise ValueError(f"SAC needs Box or Dict observations, got {type(observation_space).__name__}")
            self.out_dim = int(math.prod(observation_space.shape))
            return
        keys = set(observation_space.spaces)
        if "pixels" not in keys or keys - {"pixels", "proprio"}:
            raise ValueError(f"Dict observations must hold 'pixels' and optionally 'proprio', got {sorted(keys)}")
        if encoder not in CONV_ENCODERS:
            raise ValueError(f"unknown encoder {encoder!r}; choose one of {', '.join(CONV_ENCODERS)}")
        h, w, c = observation_space["pixels"].shape
        if h != w:
            raise ValueError(f"encoders expect square images, got {h}x{w}")
        self.conv = CONV_ENCODERS[encoder](c, h, preset_filters(encoder, filters))
        # NHWC: CPU max-pool and conv kernels run several times faster on it (5x for the pool).
        self.conv.to(memory_format=torch.channels_last)
        dim = self.conv.repr_dim
        if feature_dim:
            self.project = nn.Sequential(nn.Linear(dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
            dim = feature_dim
        else:
            self.project = nn.Identity()
        self.proprio_dim = int(math.prod(observation_space["proprio"].shape)) if "proprio" in keys else 0
        self.out_dim = dim + self.proprio_dim

    def forward(self, obs: torch.Tensor | dict[str, torch.Tensor]) -> torch.Tensor:
        if not self.pixels:
            return obs.float().flatten(1)
        # NHWC (a no-op for the replay buffer's and `act`'s tensors); .float() keeps the layout.
        pixels = preprocess_pixels(obs["pixels"].contiguous(memory_format=torch.channels_last))
        with hidden_autocast(pixels.device, self.bf16):  # convs and projection; LayerNorm runs in float32
            features = self.project(self.conv(pixels)).float()
        if self.proprio_dim:
            features = torch.cat([features, obs["proprio"].float().flatten(1)], dim=1)
        return features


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

    `bf16`: hidden layers under bfloat16 autocast (see `hidden_autocast`); the output layer is float32.
    """

    def __init__(self, in_dim: int, action_dim: int, hidden: Sequence[int] = (256, 256), bf16: bool = False):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * action_dim)
        self.bf16 = bf16

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        *hidden, output = self.net  # not self.net[:-1]: slicing builds a new Sequential on every call
        h = features
        with hidden_autocast(features.device, self.bf16):
            for layer in hidden:
                h = layer(h)
        mean, raw_log_std = output(h.float()).chunk(2, dim=-1)
        # LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) (tanh + 1) / 2: tanh keeps gradients alive at the
        # bounds, where a hard clamp would zero them.
        log_std = (torch.tanh(raw_log_std) * _HALF_LOG_STD_RANGE).add_(LOG_STD_MIN + _HALF_LOG_STD_RANGE)
        return mean, log_std

    def sample(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in (-1, 1) and its log-probability.

        The log-probability is `tanh_gaussian_log_prob(pre_tanh, mean, log_std)`, written with the
        noise: (pre_tanh - mean) / std is the noise drawn, so the Gaussian term is -noise^2 / 2 - log_std
        - log(2 pi) / 2, and its part in pre_tanh carries no gradient (its derivative through the
        reparameterisation is zero). The same values and gradients, to rounding, in half the
        operations: a state update runs a few hundred small tensor ops, each costing microseconds.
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
    """`num_q` Q-networks evaluated together: one matmul per layer for all of them.

    Hidden layers are batched with torch.baddbmm over stacked (num_q, in, out) weights,
    activations kept as (num_q, B, width). The first layer's weights are stored as one
    (in, num_q * width) matrix and read as (num_q, in, width) through a view; the output
    layer is a dot product per row (multiply and sum), not a batched matrix-vector
    product, whose CPU kernels (forward and both gradients) took 5-15x longer here.
    Each network is initialised like nn.Linear. Returns Q-values of shape (num_q, B).
    `bf16`: hidden layers under bfloat16 autocast (see `hidden_autocast`); the output
    layer, so the Q-values, is float32.
    """

    def __init__(self, in_dim: int, hidden: Sequence[int] = (256, 256), num_q: int = 2, bf16: bool = False):
        super().__init__()
        if not hidden:
            raise ValueError("TwinQ needs at least one hidden layer")
        self.num_q = num_q
        self.bf16 = bf16
        self.width0 = hidden[0]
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
        with hidden_autocast(x.device, self.bf16):
            # (num_q, B, width) from the start: no transposing copy of activations, nor of their gradients.
            h = torch.baddbmm(self.b0.view(num_q, 1, width), x.expand(num_q, batch, in_dim), w0).relu_()
            for w, b in hidden:
                h = torch.baddbmm(b, h, w).relu_()
        return (h.float() * w_out.transpose(1, 2)).sum(-1) + b_out.view(num_q, 1)
