"""AsterNet models (PyTorch): one file per model, with the same anatomy.

- :mod:`asternav.model.asternet`: the paper's DenseNet121 U-Net (``name = "asternet"``).
- :mod:`asternav.model.lite`: a small U-Net for CPUs (``name = "lite"``).
- :mod:`asternav.model.blocks`: the input stretch, decoder block and head they share.

Every model maps ``image`` (float32 ``[N, 1, H, W]``, the generator's / camera's linear
sensor values, un-normalised) to ``(depth, log_variance)``, both ``[N, 1, H, W]``: depth
in metres inside ``[depth_min_m, depth_max_m]`` and ln sigma^2 (m^2) inside
:data:`~asternav.model.blocks.LOG_VARIANCE_RANGE`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import nn

from asternav.model.asternet import AsterNet, AsterNetConfig
from asternav.model.blocks import LOG_VARIANCE_RANGE
from asternav.model.lite import AsterNetLite, LiteConfig

__all__ = [
    "LOG_VARIANCE_RANGE",
    "MODELS",
    "AsterNet",
    "AsterNetConfig",
    "AsterNetLite",
    "LiteConfig",
    "ModelConfig",
    "build_model",
]

MODELS = ("asternet", "lite")


@dataclass
class ModelConfig:
    """Which model, and the settings every model shares (``[model]``)."""

    name: str = "asternet"
    """``"asternet"`` (DenseNet121 U-Net, the paper's) or ``"lite"``."""
    depth_min_m: float = 0.4
    """Lower end of the depth head's range, metres; below the bank's nearest plane."""
    depth_max_m: float = 2.75
    """Upper end of the depth head's range, metres; above the bank's farthest plane."""
    input_gain: float = 1000.0
    """Gain g of the input stretch asinh(g x) / asinh(g): x = 1/g is where it turns from
    linear to logarithmic (the noise floor of a dark frame is about 1e-3)."""
    asternet: AsterNetConfig = field(default_factory=AsterNetConfig)
    lite: LiteConfig = field(default_factory=LiteConfig)


def build_model(config: ModelConfig) -> nn.Module:
    """The model ``config`` names, freshly initialised (no pretrained weights anywhere)."""
    shared = {
        "depth_min_m": config.depth_min_m,
        "depth_max_m": config.depth_max_m,
        "input_gain": config.input_gain,
    }
    if config.name == "asternet":
        return AsterNet(config.asternet, **shared)
    if config.name == "lite":
        return AsterNetLite(config.lite, **shared)
    raise ValueError(f"unknown model {config.name!r}: expected one of {', '.join(MODELS)}")
