"""Shapes, output ranges and the shared anatomy of both AsterNet variants."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")

from asternav.model import (  # noqa: E402
    LOG_VARIANCE_RANGE,
    AsterNetConfig,
    LiteConfig,
    ModelConfig,
    build_model,
)
from asternav.model.blocks import DecoderBlock, InputStretch  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)


def randomise_head(model: torch.nn.Module) -> None:
    """The head starts at zero weights (constant outputs); give it some so outputs vary."""
    with torch.no_grad():
        model.head.conv.weight.normal_(0.0, 2.0)


@pytest.mark.parametrize(
    ("name", "height", "width"),
    [("lite", 64, 64), ("lite", 50, 70), ("asternet", 64, 64), ("asternet", 70, 90)],
)
def test_shapes_and_ranges(name: str, height: int, width: int) -> None:
    config = ModelConfig(name=name, depth_min_m=0.4, depth_max_m=2.75)
    model = build_model(config)
    randomise_head(model)
    image = torch.rand(2, 1, height, width) * 0.05
    model.train()
    depth, log_variance = model(image)
    assert depth.shape == log_variance.shape == (2, 1, height, width)
    assert depth.dtype == log_variance.dtype == torch.float32
    model.eval()
    with torch.no_grad():
        depth, log_variance = model(image)
    assert depth.shape == (2, 1, height, width)
    assert float(depth.min()) >= 0.4
    assert float(depth.max()) <= 2.75
    lo, hi = LOG_VARIANCE_RANGE
    assert lo <= float(log_variance.min()) <= float(log_variance.max()) <= hi
    assert float(depth.std()) > 0, "a randomised head should not give a constant map"
    # Depth is positive and every output is finite even for extreme and negative inputs.
    extreme = torch.tensor([-0.07, 0.0, 1.0, 50.0]).repeat(height * width // 4 + 1)
    extreme = extreme[: height * width].reshape(1, 1, height, width)
    with torch.no_grad():
        depth, log_variance = model(extreme)
    assert torch.isfinite(depth).all()
    assert torch.isfinite(log_variance).all()
    assert float(depth.min()) > 0


def test_initial_outputs_are_mid_range_depth_and_quarter_metre_sigma() -> None:
    model = build_model(ModelConfig(name="lite", depth_min_m=0.5, depth_max_m=2.5)).eval()
    with torch.no_grad():
        depth, log_variance = model(torch.rand(1, 1, 32, 32))
    assert torch.allclose(depth, torch.full_like(depth, 1.5))
    assert torch.allclose(torch.exp(0.5 * log_variance), torch.full_like(depth, 0.25), rtol=1e-4)


def test_asternet_is_densenet121_with_one_input_channel() -> None:
    model = build_model(ModelConfig(name="asternet"))
    assert model.stem[0].in_channels == 1
    assert model.stem[0].out_channels == 64
    layers = [len(block) for block in (model.block1, model.block2, model.block3, model.block4)]
    assert layers == [6, 12, 24, 16]  # DenseNet121's block configuration
    features = model.forward_features(torch.rand(1, 1, 64, 64))
    assert [f.shape[1] for f in features] == [64, 256, 512, 1024, 1024]
    assert [f.shape[-1] for f in features] == [32, 16, 8, 4, 2]
    assert all(isinstance(block, DecoderBlock) for block in model.decoder)


def test_lite_width_and_depth_are_configurable() -> None:
    small = build_model(
        ModelConfig(name="lite", lite=LiteConfig(widths=[8, 16, 32], convs_per_level=1))
    )
    large = build_model(ModelConfig(name="lite", lite=LiteConfig(widths=[16, 32, 64, 128, 256])))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(small) < count(large)
    assert len(small.levels) == 3
    features = small.forward_features(torch.rand(1, 1, 64, 64))
    assert [f.shape[1] for f in features] == [1, 8, 16, 32]
    assert [f.shape[-1] for f in features] == [64, 32, 16, 8]  # stem stride 2 by default
    full = build_model(
        ModelConfig(name="lite", lite=LiteConfig(widths=[8, 16], stem_stride=1))
    ).eval()
    extra = build_model(
        ModelConfig(name="lite", lite=LiteConfig(widths=[8, 16], full_res_width=4))
    ).eval()
    for model in (full, extra):
        with torch.no_grad():
            depth, _ = model(torch.rand(1, 1, 40, 48))
        assert depth.shape == (1, 1, 40, 48)


def test_input_stretch_is_asinh_and_maps_one_to_one() -> None:
    stretch = InputStretch(1000.0)
    x = torch.tensor([-0.05, -1e-4, 0.0, 1e-3, 0.1, 1.0])
    expected = torch.asinh(1000.0 * x) / torch.asinh(torch.tensor(1000.0))
    assert torch.allclose(stretch(x), expected, atol=1e-6)
    assert float(stretch(torch.tensor(1.0))) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        (ModelConfig(name="unet9000"), "unknown model"),
        (ModelConfig(name="lite", depth_min_m=2.0, depth_max_m=1.0), "depth range"),
        (ModelConfig(name="lite", input_gain=0.0), "input gain"),
        (ModelConfig(name="lite", lite=LiteConfig(widths=[8])), "lite.widths"),
        (ModelConfig(name="lite", lite=LiteConfig(stem_stride=4)), "stem_stride"),
        (ModelConfig(name="asternet", asternet=AsterNetConfig(decoder_widths=[8])), "decoder"),
    ],
)
def test_bad_model_configs_are_named(config: ModelConfig, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_model(config)
