"""AsterNet as the paper describes it (§II-B): a U-Net whose encoder is torchvision's
DenseNet121 (no pretrained weights) with a one-channel first convolution.

Anatomy (shared with every model file): ``forward_features`` (stretched image -> encoder
features, finest first), ``forward_decoder`` (features -> full-resolution feature map),
``forward_head`` (-> depth, log_variance at the input's size) and ``forward``.

Encoder strides and channels at an H x W input: stem (conv0, norm0, relu0) /2, 64;
dense block 1 /4, 256; block 2 /8, 512; block 3 /16, 1024; block 4 (after norm5) /32, 1024.
The decoder climbs from block 4 with one :class:`DecoderBlock` per factor of two, taking
blocks 3, 2 and 1 as skips (paper: "skip connections ... from the output of each dense
block"). Two blocks more bring it from /4 to full resolution; the first of them also takes
the stem as a skip, an addition to the paper (off with ``stem_skip = false``) that gives
the /2 block something finer than the /4 features to place depth edges with.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from asternav.model.blocks import DecoderBlock, DepthHead, InputStretch

__all__ = ["AsterNet", "AsterNetConfig"]

_SKIP_CHANNELS = (64, 256, 512, 1024)  # stem, dense blocks 1..3
_BOTTLENECK_CHANNELS = 1024  # dense block 4 after norm5


@dataclass
class AsterNetConfig:
    """The full model's own settings (``[model.asternet]`` in a training config)."""

    decoder_widths: list[int] = field(default_factory=lambda: [256, 128, 64, 32, 16])
    """Output channels of the five decoder blocks, /16 up to full resolution."""
    stem_skip: bool = True
    """Feed the stem's /2 features to the /2 decoder block (not in the paper)."""


class AsterNet(nn.Module):
    """DenseNet121 U-Net; ``forward(image [N,1,H,W]) -> (depth, log_variance)``."""

    def __init__(
        self,
        config: AsterNetConfig,
        *,
        depth_min_m: float,
        depth_max_m: float,
        input_gain: float,
    ) -> None:
        super().__init__()
        from torchvision.models import densenet121

        if len(config.decoder_widths) != 5 or min(config.decoder_widths) < 1:
            raise ValueError(
                "asternet.decoder_widths must be 5 positive channel counts (/16 .. /1), "
                f"got {config.decoder_widths}"
            )
        self.config = config
        self.stretch = InputStretch(input_gain)
        features = densenet121(weights=None).features
        # The paper's one change to DenseNet121: a single-channel first convolution.
        features.conv0 = nn.Conv2d(1, 64, kernel_size=7, stride=2, padding=3, bias=False)
        nn.init.kaiming_normal_(features.conv0.weight)
        self.stem = nn.Sequential(features.conv0, features.norm0, features.relu0)
        self.pool = features.pool0
        self.block1, self.trans1 = features.denseblock1, features.transition1
        self.block2, self.trans2 = features.denseblock2, features.transition2
        self.block3, self.trans3 = features.denseblock3, features.transition3
        self.block4, self.norm5 = features.denseblock4, features.norm5

        w = config.decoder_widths
        stem_channels = _SKIP_CHANNELS[0] if config.stem_skip else 0
        self.decoder = nn.ModuleList(
            [
                DecoderBlock(_BOTTLENECK_CHANNELS, _SKIP_CHANNELS[3], w[0]),  # /16
                DecoderBlock(w[0], _SKIP_CHANNELS[2], w[1]),  # /8
                DecoderBlock(w[1], _SKIP_CHANNELS[1], w[2]),  # /4
                DecoderBlock(w[2], stem_channels, w[3]),  # /2
                DecoderBlock(w[3], 0, w[4]),  # /1
            ]
        )
        self.head = DepthHead(w[4], depth_min_m=depth_min_m, depth_max_m=depth_max_m)

    def forward_features(self, image: torch.Tensor) -> list[torch.Tensor]:
        """Encoder outputs, finest first: stem, dense blocks 1, 2, 3 and 4."""
        stem = self.stem(self.stretch(image))
        b1 = self.block1(self.pool(stem))
        b2 = self.block2(self.trans1(b1))
        b3 = self.block3(self.trans2(b2))
        b4 = torch.relu(self.norm5(self.block4(self.trans3(b3))))
        return [stem, b1, b2, b3, b4]

    def forward_decoder(self, features: list[torch.Tensor]) -> torch.Tensor:
        """The full-resolution decoder feature map (input size if it is a multiple of 32)."""
        stem, b1, b2, b3, b4 = features
        skips: list[torch.Tensor | None] = [b3, b2, b1, stem if self.config.stem_skip else None]
        x = b4
        for block, skip in zip(self.decoder, [*skips, None], strict=True):
            x = block(x, skip)
        return x

    def forward_head(
        self, x: torch.Tensor, image: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth (metres) and log-variance (ln m^2), ``[N, 1, H, W]`` each at ``image``'s
        size (sizes that are not multiples of 32 come out of the decoder a few pixels off)."""
        depth, log_variance = self.head(x, image)
        return depth, log_variance

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_head(self.forward_decoder(self.forward_features(image)), image)
