"""AsterNet-lite: a small U-Net of configurable width and depth for CPUs and tiny robots.

The anatomy is that of :mod:`asternav.model.asternet` (``forward_features``,
``forward_decoder``, ``forward_head``, ``forward``), and so are the input stretch, the
decoder block and the head; only the encoder differs. The encoder is a plain VGG-style
one: per level, ``convs_per_level`` x (3x3 conv -> BN -> ReLU) at ``widths[i]`` channels,
with 2x2 max-pooling between levels; the decoder climbs back level by level with each
encoder level as its skip.

With ``stem_stride = 2`` (the default) the first level runs at half resolution, behind a
stride-2 first convolution, which divides the cost of every level by four. The head then
works at half resolution too, and its two pre-activation channels are upsampled
bilinearly to the input size. Measured in ONNX Runtime on a 2-core CPU, full-resolution
layers cost more than half of the frame time while the blur patterns they would resolve
span 6 to 15 working pixels; ``full_res_width > 0`` adds one full-resolution decoder block
(with the stretched input as its skip) for those who can afford it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the PyTorch idiom)

from asternav.model.blocks import DecoderBlock, DepthHead, InputStretch

__all__ = ["AsterNetLite", "LiteConfig"]


@dataclass
class LiteConfig:
    """The lite model's own settings (``[model.lite]`` in a training config)."""

    widths: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    """Channels per encoder level, finest first; the number of entries is the depth."""
    convs_per_level: int = 2
    """3x3 conv-BN-ReLU units per encoder level."""
    stem_stride: int = 2
    """1: the first level at full resolution; 2: at half resolution (see module docs)."""
    full_res_width: int = 0
    """With ``stem_stride = 2``: channels of an extra full-resolution decoder block
    (0 = none; the head's outputs are upsampled instead)."""


def _conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class AsterNetLite(nn.Module):
    """Small U-Net; ``forward(image [N,1,H,W]) -> (depth, log_variance)``."""

    def __init__(
        self,
        config: LiteConfig,
        *,
        depth_min_m: float,
        depth_max_m: float,
        input_gain: float,
    ) -> None:
        super().__init__()
        widths = list(config.widths)
        if len(widths) < 2 or min(widths) < 1:
            raise ValueError(f"lite.widths needs >= 2 positive channel counts, got {widths}")
        if config.convs_per_level < 1:
            raise ValueError(f"lite.convs_per_level must be >= 1, got {config.convs_per_level}")
        if config.stem_stride not in (1, 2):
            raise ValueError(f"lite.stem_stride must be 1 or 2, got {config.stem_stride}")
        if config.full_res_width < 0:
            raise ValueError(f"lite.full_res_width must be >= 0, got {config.full_res_width}")
        self.config = config
        self.stretch = InputStretch(input_gain)
        levels = []
        previous = 1
        for i, width in enumerate(widths):
            stride = config.stem_stride if i == 0 else 1
            units = [_conv_bn_relu(previous, width, stride)]
            units += [_conv_bn_relu(width, width) for _ in range(config.convs_per_level - 1)]
            levels.append(nn.Sequential(*units))
            previous = width
        self.levels = nn.ModuleList(levels)
        # Level i + 1 comes up to level i with level i's features as the skip.
        self.decoder = nn.ModuleList(
            DecoderBlock(widths[i + 1], widths[i], widths[i])
            for i in reversed(range(len(widths) - 1))
        )
        self.to_full: DecoderBlock | None = None
        head_in = widths[0]
        if config.stem_stride == 2 and config.full_res_width > 0:
            self.to_full = DecoderBlock(widths[0], 1, config.full_res_width)
            head_in = config.full_res_width
        self.head = DepthHead(head_in, depth_min_m=depth_min_m, depth_max_m=depth_max_m)

    def forward_features(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The stretched input, then each encoder level's output, finest first."""
        x = self.stretch(image)
        features = [x]
        for i, level in enumerate(self.levels):
            if i > 0:
                x = F.max_pool2d(x, 2)
            x = level(x)
            features.append(x)
        return features

    def forward_decoder(self, features: list[torch.Tensor]) -> torch.Tensor:
        """The decoder's last feature map: at the first level's resolution, or at full
        resolution with ``full_res_width``."""
        stretched, levels = features[0], features[1:]
        x = levels[-1]
        for block, skip in zip(self.decoder, reversed(levels[:-1]), strict=True):
            x = block(x, skip)
        if self.to_full is not None:
            x = self.to_full(x, stretched)
        return x

    def forward_head(
        self, x: torch.Tensor, image: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth (metres) and log-variance (ln m^2), ``[N, 1, H, W]`` each at ``image``'s
        size (also when pooling lost a pixel of an odd size)."""
        depth, log_variance = self.head(x, image)
        return depth, log_variance

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_head(self.forward_decoder(self.forward_features(image)), image)
