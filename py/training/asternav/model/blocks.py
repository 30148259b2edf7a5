"""Building blocks that every AsterNet variant shares: the input stretch, the decoder block
of paper §II-B, and the two-output head. Keeping them in one place is what gives the model
files the same anatomy and the same output semantics."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the PyTorch idiom)

__all__ = ["LOG_VARIANCE_RANGE", "DecoderBlock", "DepthHead", "InputStretch", "resize_to"]

LOG_VARIANCE_RANGE = (-14.0, 4.0)
"""Bounds of the ``log_variance`` output, ln(m^2): sigma from about 0.9 mm to 7.4 m. A
bounded head keeps ``exp(-s)`` of Eq. 5 finite from the first step, when a raw output could
be any value."""


class InputStretch(nn.Module):
    """Maps the raw linear sensor image to a network-friendly range, inside the graph.

    ``y = asinh(g * x) / asinh(g)``: linear for the faint values near the noise floor
    (where most far dots live, ~1e-3) and logarithmic for bright near dots, which may
    saturate at 1; it maps 1 to 1 and is defined for the slightly negative values that
    read noise below the black level produces. The gain ``g`` is fixed (a constant, not a
    parameter), so the exported graph is a pure function of the documented input.
    """

    def __init__(self, gain: float) -> None:
        super().__init__()
        if not gain > 0:
            raise ValueError(f"input gain must be > 0, got {gain}")
        # Plain floats, not buffers: they become constants of the exported graph.
        self.gain = float(gain)
        self.scale = 1.0 / math.asinh(self.gain)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        # asinh spelled out (odd symmetry, then log(t + sqrt(t^2 + 1)) for t >= 0, which
        # has no cancellation): the TorchScript ONNX exporter has no aten::asinh, and this
        # keeps the graph exportable either way.
        t = image * self.gain
        magnitude = t.abs()
        root = torch.sqrt(magnitude * magnitude + 1.0)
        return torch.sign(t) * torch.log(magnitude + root) * self.scale


def resize_to(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``x`` resized bilinearly to ``like``'s height and width (unchanged if equal)."""
    if x.shape[-2:] == like.shape[-2:]:
        return x
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)


class DecoderBlock(nn.Module):
    """Bilinear x2 upsampling, then the skip (resized to match) concatenated, then
    BN -> ReLU -> 3x3 convolution (stride 1, padding 1) -> BN -> ReLU (paper §II-B)."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        joined = in_channels + skip_channels
        self.skip_channels = skip_channels
        self.norm_in = nn.BatchNorm2d(joined)
        self.conv = nn.Conv2d(joined, out_channels, kernel_size=3, stride=1, padding=1, bias=False)
        self.norm_out = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, resize_to(skip, x)], dim=1)
        x = F.relu(self.norm_in(x))
        return F.relu(self.norm_out(self.conv(x)))


class DepthHead(nn.Module):
    """A 3x3 convolution to two channels, squashed into bounded outputs.

    - ``depth = depth_min + (depth_max - depth_min) * sigmoid(a)``, metres: positive by
      construction, and a range slightly wider than the bank's so that the nearest and
      farthest planes are reachable without saturating the sigmoid.
    - ``log_variance = lo + (hi - lo) * sigmoid(b)`` with ``(lo, hi)`` =
      :data:`LOG_VARIANCE_RANGE`: ln of the predicted variance in m^2, so
      ``exp(log_variance / 2)`` is sigma in metres.
    """

    def __init__(self, in_channels: int, *, depth_min_m: float, depth_max_m: float) -> None:
        super().__init__()
        if not 0 < depth_min_m < depth_max_m:
            raise ValueError(
                f"depth range must satisfy 0 < min < max, got [{depth_min_m}, {depth_max_m}]"
            )
        self.depth_min_m, self.depth_max_m = float(depth_min_m), float(depth_max_m)
        self.conv = nn.Conv2d(in_channels, 2, kernel_size=3, padding=1)
        # Start in the middle of the depth range and at sigma = 0.25 m, so the first steps
        # of Eq. 5 neither explode nor need to climb out of a saturated sigmoid.
        nn.init.zeros_(self.conv.weight)
        lo, hi = LOG_VARIANCE_RANGE
        start = (math.log(0.25**2) - lo) / (hi - lo)
        assert self.conv.bias is not None
        with torch.no_grad():
            self.conv.bias.copy_(torch.tensor([0.0, math.log(start / (1 - start))]))

    def forward(
        self, x: torch.Tensor, like: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Outputs at ``x``'s size, or at ``like``'s: the two pre-activation channels are
        resized bilinearly before the squashing, so a half-resolution head costs only a
        two-channel upsampling."""
        raw = self.conv(x).float()
        if like is not None:
            raw = resize_to(raw, like)
        lo, hi = LOG_VARIANCE_RANGE
        span = self.depth_max_m - self.depth_min_m
        depth = self.depth_min_m + span * torch.sigmoid(raw[:, 0:1])
        log_variance = lo + (hi - lo) * torch.sigmoid(raw[:, 1:2])
        return depth, log_variance
