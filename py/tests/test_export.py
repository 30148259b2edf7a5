"""ONNX export: files, metadata, checker, ONNX Runtime vs torch parity, references."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from asternav import cli, configfile, export, optics, train  # noqa: E402
from asternav.infer import REQUIRED_METADATA, InputError, OnnxDepthModel  # noqa: E402


@pytest.fixture(scope="module")
def bank_dir(tmp_path_factory: pytest.TempPathFactory, small_bank: optics.Bank) -> Path:
    path = tmp_path_factory.mktemp("bank") / "coded"
    small_bank.save(path)
    return path


def trained(run: Path, bank: Path, model: str, size: tuple[int, int]) -> Path:
    values: dict[str, Any] = {}
    settings = {
        "model.name": model,
        "model.lite.widths": [8, 16, 32],
        "data.bank": str(bank),
        "data.train_count": 8,
        "data.val_count": 0,
        "data.height_px": size[0],
        "data.width_px": size[1],
        "optim.batch_size": 4,
        "optim.epochs": 1,
        "run.threads": 1,
        "run.progress": False,
        "run.tensorboard": False,
    }
    for key, value in settings.items():
        configfile.set_dotted(values, key, value)
    train.train(configfile.from_dict(train.TrainConfig, values), run)
    return run / "ckpt.pt"


@pytest.fixture(scope="module")
def lite_checkpoint(tmp_path_factory: pytest.TempPathFactory, bank_dir: Path) -> Path:
    torch.set_num_threads(1)
    return trained(tmp_path_factory.mktemp("lite"), bank_dir, "lite", (40, 48))


def test_lite_export_files_metadata_and_parity(tmp_path: Path, lite_checkpoint: Path) -> None:
    out = tmp_path / "models" / "m.onnx"
    result = export.export(lite_checkpoint, out, height=40, width=56, references=3)
    assert result.model == out
    assert out.exists()
    assert result.model_b1 == tmp_path / "models" / "m.b1.onnx"
    assert result.model_b1.exists()
    assert result.sidecar.exists()
    assert result.references.is_dir()
    for key in REQUIRED_METADATA:
        assert key in result.metadata
    for path in (result.model, result.model_b1):
        proto = onnx.load(str(path))
        onnx.checker.check_model(proto, full_check=True)
        assert {o.domain: o.version for o in proto.opset_import}[""] >= 17
        meta = {p.key: p.value for p in proto.metadata_props}
        assert meta["input_height"] == "40"
        assert meta["input_width"] == "56"
        assert meta["aperture"] == "coded"
        assert float(meta["focus_distance_m"]) == pytest.approx(0.5)
        assert (float(meta["depth_min_m"]), float(meta["depth_max_m"])) == (0.75, 2.5)
        assert meta["bank_sha256"] == train.load_checkpoint(lite_checkpoint)["bank"]["sha256"]
        semantics = json.loads(meta["output_semantics"])
        assert set(semantics) >= {"depth", "log_variance"}
        # The fixture trains with the paper's masked loss, and the metadata says so.
        assert "left out of the loss" in semantics["no_return"]
        assert [i.name for i in proto.graph.input] == ["image"]
        assert [o.name for o in proto.graph.output] == ["depth", "log_variance"]
        dims = [d.dim_value or d.dim_param for d in proto.graph.input[0].type.tensor_type.shape.dim]
        assert dims[1:] == [1, 40, 56]
        assert (dims[0] == 1) == (path == result.model_b1)
    assert result.parity["max_abs_diff_depth"] <= export.PARITY_TOLERANCE["depth"]
    assert result.parity["max_abs_diff_log_variance"] <= export.PARITY_TOLERANCE["log_variance"]

    # The reference frames reproduce in ONNX Runtime, in any batch size.
    image = np.load(result.references / "image.npy")
    depth = np.load(result.references / "depth.npy")
    assert image.shape == depth.shape == (3, 1, 40, 56)
    assert image.dtype == np.float32
    model = OnnxDepthModel(out)
    for frames, want in (
        (image, depth),
        (image[:1], depth[:1]),
        (np.concatenate([image, image]), np.concatenate([depth, depth])),
    ):
        np.testing.assert_allclose(model.predict(frames).depth, want, atol=1e-4)
    np.testing.assert_allclose(
        OnnxDepthModel(result.model_b1).predict(image).log_variance,
        np.load(result.references / "log_variance.npy"),
        atol=1e-3,
    )
    # The exported graph normalises internally and matches torch's checkpoint model.
    checkpoint = train.load_checkpoint(lite_checkpoint)
    from asternav.model import build_model

    net = build_model(checkpoint["train_config"].model).eval()
    net.load_state_dict(checkpoint["model"])
    with torch.no_grad():
        ours = net(torch.from_numpy(image))[0].numpy()
    np.testing.assert_allclose(ours, depth, atol=1e-6)
    with pytest.raises(InputError, match="1 channel"):
        model.predict(np.zeros((1, 2, 40, 56), np.float32))
    with pytest.raises(InputError, match="takes 56x40"):
        model.predict(np.zeros((1, 1, 40, 48), np.float32))
    bad = image.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        model.predict(bad)


def test_asternet_export_parity(tmp_path: Path, bank_dir: Path) -> None:
    torch.set_num_threads(2)
    checkpoint = trained(tmp_path / "run", bank_dir, "asternet", (64, 64))
    result = export.export(checkpoint, tmp_path / "full.onnx", height=64, width=64, references=2)
    assert result.metadata["model_name"] == "asternet"
    assert result.parity["max_abs_diff_depth"] <= export.PARITY_TOLERANCE["depth"]
    prediction = OnnxDepthModel(result.model_b1).predict(np.load(result.references / "image.npy"))
    assert prediction.depth.shape == (2, 1, 64, 64)


def test_export_errors(
    tmp_path: Path, lite_checkpoint: Path, other_bank: optics.Bank, capsys: Any
) -> None:
    with pytest.raises(export.ExportError, match=r"\.onnx"):
        export.export(lite_checkpoint, tmp_path / "m.pt")
    with pytest.raises(export.ExportError, match="within the bank"):
        export.export(lite_checkpoint, tmp_path / "m.onnx", height=4000)
    other = tmp_path / "other"
    other_bank.save(other)
    with pytest.raises(export.ExportError, match="trained on"):
        export.export(lite_checkpoint, tmp_path / "m.onnx", bank_path=other)
    args = ["export", "--checkpoint", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "m.onnx")]
    assert cli.main(args) == 2
    assert "no such checkpoint" in capsys.readouterr().err


def test_export_cli(tmp_path: Path, lite_checkpoint: Path, capsys: Any) -> None:
    out = tmp_path / "cli.onnx"
    args = ["export", "--checkpoint", str(lite_checkpoint), "--out", str(out)]
    assert cli.main([*args, "--height", "32", "--width", "32", "--references", "1"]) == 0
    assert "ONNX Runtime vs torch" in capsys.readouterr().out
    assert OnnxDepthModel(out).metadata["input_height"] == "32"


def test_output_semantics_record_the_no_return_supervision() -> None:
    assert "at least 2.5 m" in export.output_semantics(2.5)["no_return"]
    assert "left out of the loss" in export.output_semantics(0.0)["no_return"]
