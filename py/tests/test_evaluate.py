"""Evaluation metrics against hand-computed values, on synthetic predictions; the ONNX
inference wrapper's input checks; eval without torch."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from asternav import data, evaluate, optics
from asternav.infer import InputError, ModelError, OnnxDepthModel

SMALL = {"width_px": 64, "height_px": 48}
REPO = Path(__file__).resolve().parents[2]


def frames(values: list[float]) -> npt.NDArray[np.float32]:
    return np.asarray(values, dtype=np.float32).reshape(1, 1, 1, len(values))


def test_metrics_match_hand_computed_values() -> None:
    target = frames([1.0, 2.0, 0.0])
    valid = frames([1, 1, 0]).astype(bool)
    depth = frames([1.1, 1.5, 7.0])  # errors +0.1 and -0.5; the third pixel is not valid
    sigma = frames([0.2, 0.3, 0.01])
    log_variance = 2 * np.log(sigma)
    m = evaluate.depth_metrics(depth, log_variance, target, valid, planes_m=[1.0, 2.0, 3.0])
    assert m["valid_pixels"] == 2
    assert m["valid_fraction"] == pytest.approx(2 / 3)
    assert m["l1_m"] == pytest.approx(0.3, rel=1e-6)
    assert m["l1_pct"] == pytest.approx(100 * (0.1 / 1 + 0.5 / 2) / 2, rel=1e-5)
    assert m["rmse_m"] == pytest.approx(math.sqrt((0.1**2 + 0.5**2) / 2), rel=1e-5)
    assert m["bias_m"] == pytest.approx(-0.2, rel=1e-5)
    planes = {row["depth_m"]: row for row in m["per_plane"]}
    assert planes[1.0]["pixels"] == 1
    assert planes[1.0]["l1_m"] == pytest.approx(0.1, rel=1e-5)
    assert planes[2.0]["l1_pct"] == pytest.approx(25.0, rel=1e-5)
    assert planes[2.0]["bias_m"] == pytest.approx(-0.5, rel=1e-5)
    assert planes[2.0]["mean_sigma_m"] == pytest.approx(0.3, rel=1e-5)
    assert planes[3.0]["pixels"] == 0
    assert math.isnan(planes[3.0]["l1_m"])
    calibration = m["calibration"]
    assert calibration["within_1sigma"] == 0.5  # 0.1 <= 0.2, but 0.5 > 0.3
    assert calibration["within_2sigma"] == 1.0  # 0.5 <= 0.6
    assert calibration["rms_sigma_m"] == pytest.approx(math.sqrt((0.04 + 0.09) / 2), rel=1e-5)
    assert sum(b["pixels"] for b in calibration["bins"]) == 2
    by_sigma = {round(b["mean_sigma_m"], 4): b for b in calibration["bins"]}
    if len(by_sigma) == 2:
        assert by_sigma[0.2]["mean_abs_error_m"] == pytest.approx(0.1, rel=1e-5)
        assert by_sigma[0.3]["rmse_m"] == pytest.approx(0.5, rel=1e-5)


def test_no_return_pixels_are_scored_by_what_the_planner_would_dodge() -> None:
    # The first pixel is a surface and does not count. Of the three with no return, 2.5 m
    # +- 0.1 stays beyond Z_F = 1.5 m after the caution of two sigmas (2.3); 1.6 +- 0.1
    # (1.4) and 1.0 +- 0.01 do not.
    depth = frames([1.0, 2.5, 1.6, 1.0])
    sigma = frames([0.5, 0.1, 0.1, 0.01])
    target = frames([1.0, 0.0, 0.0, 0.0])
    valid = frames([1, 0, 0, 0]).astype(bool)
    m = evaluate.depth_metrics(depth, 2 * np.log(sigma), target, valid, planes_m=[1.0])
    assert m["no_return"]["pixels"] == 3
    assert m["no_return"]["near_fraction"] == pytest.approx(2 / 3)
    assert m["no_return"]["mean_depth_m"] == pytest.approx((2.5 + 1.6 + 1.0) / 3, rel=1e-6)
    assert "66.67 % of them read nearer" in evaluate.markdown(
        {**m, "count": 1, "seed": 0, "width_px": 4, "height_px": 1}
    )


def test_no_return_threshold_is_the_onboard_planner_s() -> None:
    import tomllib

    planner = tomllib.loads((REPO / "config" / "onboard.toml").read_text())["planner"]
    assert planner["foreground_depth_m"] == evaluate.PLANNER_FOREGROUND_DEPTH_M
    assert planner["caution_sigmas"] == evaluate.PLANNER_CAUTION_SIGMAS


def test_streaming_equals_one_shot() -> None:
    rng = np.random.default_rng(0)
    shape = (6, 1, 5, 7)
    target = rng.choice([0.5, 1.0, 1.5], size=shape).astype(np.float32)
    valid = rng.random(shape) > 0.3
    depth = (target + rng.normal(0, 0.1, shape)).astype(np.float32)
    log_variance = rng.normal(-4, 1, shape).astype(np.float32)
    planes = [0.5, 1.0, 1.5]
    whole = evaluate.depth_metrics(depth, log_variance, target, valid, planes_m=planes)
    streamed = evaluate.Accumulator(planes)
    for i in range(0, 6, 4):
        streamed.add(depth[i : i + 4], log_variance[i : i + 4], target[i : i + 4], valid[i : i + 4])
    assert_close(streamed.result(), whole)


def assert_close(a: Any, b: Any) -> None:
    """Equal up to float summation order."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_close(a[key], b[key])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_close(x, y)
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-9, nan_ok=True)
    else:
        assert a == b


def test_no_valid_pixel_gives_nan_not_an_error() -> None:
    zeros = frames([0.0, 0.0])
    m = evaluate.depth_metrics(zeros, zeros, zeros, zeros.astype(bool), planes_m=[1.0])
    assert m["valid_pixels"] == 0
    assert math.isnan(m["l1_m"])
    assert math.isnan(m["l1_pct"])
    text = json.dumps(evaluate._json_ready(m))
    assert "NaN" not in text


def constant_predictor(depth_m: float, sigma_m: float) -> Any:
    def predict(image: npt.NDArray[np.float32]) -> tuple[Any, Any]:
        return (
            np.full_like(image, depth_m),
            np.full_like(image, 2 * math.log(sigma_m)),
        )

    return predict


def test_evaluate_with_a_constant_predictor(small_bank: optics.Bank) -> None:
    config = data.synth_config(**SMALL)
    result = evaluate.evaluate(
        constant_predictor(1.5, 0.4),
        small_bank,
        seed=77,
        count=5,
        synth_config=config,
        batch_size=2,
        benchtop_frames=2,
    )
    m = result.metrics
    truth = data.Generator(small_bank, config).generate(seed=77, start=0, count=5)
    z = truth["depth"][truth["valid"]].astype(np.float64)
    assert m["frames"] == 5
    assert m["valid_pixels"] == z.size
    assert m["l1_m"] == pytest.approx(np.mean(np.abs(1.5 - z)), rel=1e-6)
    assert m["l1_pct"] == pytest.approx(100 * np.mean(np.abs(1.5 - z) / z), rel=1e-6)
    assert m["calibration"]["within_1sigma"] == pytest.approx(np.mean(np.abs(1.5 - z) <= 0.4))
    assert set(result.samples) == {"image", "target", "valid", "depth", "log_variance"}
    assert result.samples["image"].shape == (4, 1, 48, 64)
    # Benchtop: half the frame at each plane, so l1 = (|1.5 - Z_F| + |1.5 - Z_B|) / 2.
    pairs = {(r["z_f_m"], r["z_b_m"]): r for r in m["benchtop"]["pairs"]}
    assert set(pairs) == {(0.75, 1.5), (0.75, 2.5), (1.5, 2.5)}
    for (zf, zb), row in pairs.items():
        assert row["l1_m"] == pytest.approx((abs(1.5 - zf) + abs(1.5 - zb)) / 2, rel=1e-6)
        expected_pct = 100 * (abs(1.5 - zf) / zf + abs(1.5 - zb) / zb) / 2
        assert row["l1_pct"] == pytest.approx(expected_pct, rel=1e-6)
        assert row["foreground_l1_m"] == pytest.approx(abs(1.5 - zf), rel=1e-6)
        assert row["background_l1_m"] == pytest.approx(abs(1.5 - zb), rel=1e-6)


def test_benchtop_frames_follow_the_layout(small_bank: optics.Bank) -> None:
    config = data.synth_config(**SMALL)
    batch = evaluate.benchtop_batch(small_bank, config, z_f_m=0.75, z_b_m=2.5, seed=3, count=2)
    depth = batch["depth"][:, 0]
    assert (depth[:, :, :32] == np.float32(0.75)).all()
    assert (depth[:, :, 32:] == np.float32(2.5)).all()
    assert batch["valid"].all()
    # Each half is the one-plane frame of the same seed and index: the near half is
    # brighter (dots return as 1 / Z^2) and both halves share the frame's draws.
    image = batch["image"][:, 0]
    assert image[:, :, :32].mean() > image[:, :, 32:].mean()
    with pytest.raises(optics.ConfigError, match="bank planes"):
        evaluate.benchtop_batch(small_bank, config, z_f_m=0.8, z_b_m=2.5, seed=3, count=1)


def test_report_writes_markdown_and_plots(tmp_path: Path, small_bank: optics.Bank) -> None:
    result = evaluate.evaluate(
        constant_predictor(1.0, 0.2),
        small_bank,
        seed=1,
        count=2,
        synth_config=data.synth_config(**SMALL),
        benchtop_frames=1,
    )
    written = evaluate.write_report(result, tmp_path / "report")
    names = {p.name for p in written}
    assert names == {
        "report.md",
        "metrics.json",
        "samples.png",
        "benchtop_sample.png",
        "per_plane.png",
        "calibration.png",
        "benchtop.png",
    }
    for path in written:
        assert path.stat().st_size > 0
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| Z_F \\ Z_B (m) |" in text
    assert "Per depth plane" in text


# ---------------------------------------------------------------------------------------
# A hand-made ONNX model: depth = 1.5 + g * image, log_variance = ln(0.2^2) + 0 * image,
# with g = image_gain (0 by default: a constant prediction).


def fake_model(
    path: Path,
    *,
    height: int,
    width: int,
    bank: optics.Bank,
    batch: Any,
    image_gain: float = 0.0,
    synth: Mapping[str, Any] | None = None,
) -> Path:
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    shape = [batch, 1, height, width]
    zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
    gain = helper.make_tensor("gain", TensorProto.FLOAT, [], [image_gain])
    depth_c = helper.make_tensor("depth_c", TensorProto.FLOAT, [], [1.5])
    logvar_c = helper.make_tensor("logvar_c", TensorProto.FLOAT, [], [2 * math.log(0.2)])
    nodes = [
        helper.make_node("Mul", ["image", "zero"], ["nothing"]),
        helper.make_node("Mul", ["image", "gain"], ["scaled"]),
        helper.make_node("Add", ["scaled", "depth_c"], ["depth"]),
        helper.make_node("Add", ["nothing", "logvar_c"], ["log_variance"]),
    ]
    graph = helper.make_graph(
        nodes,
        "fake",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
        [
            helper.make_tensor_value_info("depth", TensorProto.FLOAT, shape),
            helper.make_tensor_value_info("log_variance", TensorProto.FLOAT, shape),
        ],
        initializer=[zero, gain, depth_c, logvar_c],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {
        "input_height": str(height),
        "input_width": str(width),
        "focus_distance_m": "0.5",
        "aperture": "coded",
        "depth_min_m": "0.75",
        "depth_max_m": "2.5",
        "bank_sha256": bank.sha256,
        "bank_depths_m": json.dumps([float(z) for z in bank.depths_m]),
        "synth_config": json.dumps(data.synth_config(**SMALL, **(synth or {}))),
        "train_seed": "0",
        "validation_seed": "1000003",
        "test_seed": "2000006",
        "model_name": "fake",
    }
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


@pytest.fixture
def fake_onnx(tmp_path: Path, small_bank: optics.Bank) -> Path:
    return fake_model(tmp_path / "fake.onnx", height=48, width=64, bank=small_bank, batch="N")


def test_onnx_model_rejects_bad_inputs(fake_onnx: Path, tmp_path: Path) -> None:
    model = OnnxDepthModel(fake_onnx, threads=1)
    assert (model.height, model.width) == (48, 64)
    good = np.zeros((2, 1, 48, 64), np.float32)
    prediction = model.predict(good)
    assert prediction.depth.shape == (2, 1, 48, 64)
    np.testing.assert_allclose(prediction.sigma_m, 0.2, rtol=1e-6)
    assert model.predict(np.zeros((48, 64))).depth.shape == (1, 1, 48, 64)
    with pytest.raises(InputError, match="1 channel"):
        model.predict(np.zeros((1, 3, 48, 64), np.float32))
    with pytest.raises(InputError, match="this model takes 64x48"):
        model.predict(np.zeros((1, 1, 288, 384), np.float32))
    nan = good.copy()
    nan[1, 0, 3, 4] = np.nan
    with pytest.raises(InputError, match="1 non-finite"):
        model.predict(nan)
    with pytest.raises(InputError, match="floats"):
        model.predict(np.zeros((1, 1, 48, 64), np.uint16))
    with pytest.raises(InputError, match=r"\[N, 1, H, W\]"):
        model.predict(np.zeros((1, 1, 1, 48, 64), np.float32))
    with pytest.raises(ModelError, match="no such model"):
        OnnxDepthModel(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        OnnxDepthModel(tmp_path / "junk.onnx")


def test_batch_one_models_take_many_frames(tmp_path: Path, small_bank: optics.Bank) -> None:
    path = fake_model(tmp_path / "b1.onnx", height=48, width=64, bank=small_bank, batch=1)
    model = OnnxDepthModel(path)
    assert model.fixed_batch == 1
    assert model.predict(np.zeros((3, 1, 48, 64), np.float32)).depth.shape == (3, 1, 48, 64)


def test_evaluate_model_checks_bank_and_seed(
    fake_onnx: Path, small_bank: optics.Bank, other_bank: optics.Bank
) -> None:
    result = evaluate.evaluate_model(fake_onnx, small_bank, count=3, benchtop_frames=0)
    assert result.metrics["seed"] == 2000006
    assert result.metrics["bank_matches_model"] is True
    assert "benchtop" not in result.metrics
    with pytest.raises(optics.ConfigError, match="training seed"):
        evaluate.evaluate_model(fake_onnx, small_bank, seed=0, count=1)
    assert other_bank.sha256 != small_bank.sha256
    with pytest.raises(optics.ConfigError, match="--any-bank"):
        evaluate.evaluate_model(fake_onnx, other_bank, count=1)
    elsewhere = evaluate.evaluate_model(
        fake_onnx, other_bank, count=1, allow_other_bank=True, benchtop_frames=0
    )
    assert elsewhere.metrics["bank_matches_model"] is False


EVAL_WITHOUT_TORCH = """
import json, sys
import asternav.evaluate, asternav.infer
from asternav import cli
bank, preview = sys.argv[1:3]
assert cli.main(["generate", "--bank", bank, "--preview", preview, "--preview-count", "2"]) == 0
assert cli.main(sys.argv[3:]) == 0
loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
print(json.dumps(loaded))
"""


def test_generate_and_eval_run_without_importing_torch(
    fake_onnx: Path, saved_bank: Path, tmp_path: Path
) -> None:
    out = tmp_path / "eval.json"
    report = tmp_path / "report"
    args = ["eval", "--model", str(fake_onnx), "--bank", str(saved_bank), "--seed", "5"]
    args += ["--count", "3", "--json", str(out), "--report", str(report), "--quiet"]
    args += ["--benchtop-frames", "1"]
    done = subprocess.run(
        [sys.executable, "-c", EVAL_WITHOUT_TORCH, str(saved_bank), str(tmp_path / "p.png"), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []
    metrics = json.loads(out.read_text())
    assert metrics["seed"] == 5
    assert metrics["count"] == 3
    assert metrics["l1_m"] > 0
    assert metrics["l1_pct"] > 0
    assert (report / "report.md").exists()


def test_eval_cli_errors(fake_onnx: Path, saved_bank: Path, capsys: Any) -> None:
    from asternav import cli

    args = ["eval", "--model", str(fake_onnx), "--bank", str(saved_bank), "--seed", "0"]
    assert cli.main(args) == 2
    assert "asternav: error:" in capsys.readouterr().err


def test_classical_template_matching_beats_a_constant_guess(
    small_bank: optics.Bank, tmp_path: Path
) -> None:
    options: dict[str, Any] = {"seed": 5, "count": 3, "benchtop_frames": 1, "batch_size": 3}
    matched = evaluate.evaluate_classic("tm", small_bank, **options)
    m = matched.metrics
    assert m["model"] == "classic:tm"
    spacing = float(np.median(np.diff(small_bank.depths_m)))  # planes 0.75, 1.5, 2.5 m
    assert np.unique(matched.samples["log_variance"]).tolist() == pytest.approx(
        [2 * math.log(spacing / math.sqrt(12))]
    )
    height, width = small_bank.images.shape[1:]
    config = data.synth_config(
        width_px=width, height_px=height, random_crop=False, random_flips=False
    )
    guess = evaluate.evaluate(
        constant_predictor(float(np.median(small_bank.depths_m)), 0.4),
        small_bank,
        synth_config=config,
        **options,
    ).metrics
    assert m["valid_pixels"] == guess["valid_pixels"]
    assert m["l1_m"] < guess["l1_m"]
    assert m["benchtop"]["mean_l1_pct"] < guess["benchtop"]["mean_l1_pct"]
    with pytest.raises(optics.ConfigError, match="classical method"):
        evaluate.evaluate_classic("sobel", small_bank, seed=5, count=1)
    # Like a model, the frames are that model's training frames (its noise and its
    # continuous depths), not the generator's defaults: the configs, so the frames, agree.
    trained = {"gaussian_sigma": [0.0, 0.0002], "continuous_depth_prob": 0.5}
    height, width = small_bank.images.shape[1:]
    model = fake_model(
        tmp_path / "noisy.onnx", height=height, width=width, bank=small_bank, batch=1, synth=trained
    )
    physical = {"random_crop": False, "random_flips": False}
    like = evaluate.evaluate_classic("tm", small_bank, frames_like=model, **options).metrics
    same = evaluate.evaluate_model(model, small_bank, synth_overrides=physical, **options).metrics
    assert like["synth_config"] == same["synth_config"]
    assert like["synth_config"]["gaussian_sigma"] == [0.0, 0.0002]
    assert m["synth_config"]["gaussian_sigma"] != [0.0, 0.0002]
    # The two-class DoG paints only the benchtop's two known depths.
    two_class = evaluate.evaluate_classic("dog", small_bank, **options)
    bench = two_class.benchtop_samples
    assert set(np.unique(bench["depth"]).tolist()) <= set(bench["pair"].tolist())
    assert two_class.metrics["benchtop"]["mean_l1_pct"] < guess["benchtop"]["mean_l1_pct"]


def test_eval_cli_takes_a_model_or_a_classical_method(
    fake_onnx: Path, saved_bank: Path, tmp_path: Path, capsys: Any
) -> None:
    from asternav import cli

    both = ["eval", "--model", str(fake_onnx), "--classic", "tm", "--bank", str(saved_bank)]
    assert cli.main(both) == 2
    assert "exactly one of --model" in capsys.readouterr().err
    out = tmp_path / "tm.json"
    args = ["eval", "--classic", "tm", "--bank", str(saved_bank), "--count", "2"]
    assert cli.main([*args, "--benchtop-frames", "0", "--json", str(out), "--quiet"]) == 0
    written = json.loads(out.read_text())
    assert written["seed"] == evaluate.DEFAULT_TEST_SEED
    assert math.isfinite(written["l1_m"])
    assert math.isfinite(written["l1_pct"])


def test_compare_tabulates_and_charts_eval_results(tmp_path: Path, capsys: Any) -> None:
    from asternav import cli

    runs = [
        {"model_name": "lite", "count": 8, "seed": 3, "l1_m": 0.1234, "l1_pct": 9.876,
         "benchtop": {"mean_l1_pct": 7.5}},
        {"model": "classic:tm", "count": 8, "seed": 3, "l1_m": 0.3, "l1_pct": 20.0},
    ]  # fmt: skip
    paths = []
    for i, run in enumerate(runs):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(run))
    table, plot = tmp_path / "fig8.md", tmp_path / "fig8.png"
    args = ["compare", *map(str, paths), "--markdown", str(table), "--plot", str(plot)]
    assert cli.main(args) == 0
    lines = table.read_text().splitlines()
    assert lines[2] == "| lite | 8 | 3 | 0.123 | 9.88 | 7.50 |"
    assert lines[3].startswith("| classic:tm | 8 | 3 | 0.300 | 20.00 |")
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    paths[0].write_text('{"l1_m": 1}')
    assert cli.main(["compare", str(paths[0])]) == 2
    assert "not written by asternav eval" in capsys.readouterr().err
