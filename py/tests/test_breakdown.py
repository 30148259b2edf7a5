"""`asternav eval breakdown`: each condition is the model's own held-out evaluation with
that condition's overrides, and the report computes its changes from those rows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from asternav import breakdown, cli, evaluate, optics
from test_evaluate import fake_model

COUNT = 3


@pytest.fixture
def bright_sensitive_onnx(tmp_path: Path, small_bank: optics.Bank) -> Path:
    """A model whose depth rises with the image, so brightness and noise change its error."""
    return fake_model(
        tmp_path / "bright.onnx", height=48, width=64, bank=small_bank, batch="N", image_gain=40.0
    )


def test_every_condition_is_an_independent_evaluation(
    bright_sensitive_onnx: Path, small_bank: optics.Bank
) -> None:
    names = ["as-trained", "alpha-0.05-0.1", "alpha-0.4-1", "no-gaussian", "paper-preset"]
    result = breakdown.breakdown(bright_sensitive_onnx, small_bank, names=names, count=COUNT)
    rows = {row["name"]: row for row in result["conditions"]}
    assert list(rows) == names
    for condition in breakdown.select(names):
        expected = evaluate.evaluate_model(
            bright_sensitive_onnx,
            small_bank,
            count=COUNT,
            synth_overrides=condition.overrides,
            benchtop_frames=0,
        ).metrics
        assert rows[condition.name]["l1_m"] == expected["l1_m"]
        assert rows[condition.name]["l1_pct"] == expected["l1_pct"]
        assert rows[condition.name]["seed"] == 2000006
    # The overrides reach the frames: the image-driven model errs differently under each.
    assert len({row["l1_m"] for row in rows.values()}) == len(names)
    # The as-trained row is the model's plain evaluation.
    plain = evaluate.evaluate_model(
        bright_sensitive_onnx, small_bank, count=COUNT, benchtop_frames=0
    ).metrics
    assert rows["as-trained"]["l1_m"] == plain["l1_m"]


def test_paper_preset_condition_replaces_the_whole_config(
    bright_sensitive_onnx: Path, small_bank: optics.Bank
) -> None:
    from asternav import data

    (paper,) = breakdown.select(["paper-preset"])
    metrics = evaluate.evaluate_model(
        bright_sensitive_onnx,
        small_bank,
        count=1,
        synth_overrides=paper.overrides,
        benchtop_frames=0,
    ).metrics
    expected = data.synth_config("paper", width_px=64, height_px=48)
    assert metrics["synth_config"] == expected


def test_markdown_changes_are_relative_to_the_model_s_own_frames() -> None:
    result: dict[str, Any] = {
        "model": "m.onnx",
        "count": 8,
        "conditions": [
            {
                "name": "as-trained",
                "description": "own",
                "l1_m": 0.2,
                "l1_pct": 10.0,
                "within_1sigma": 0.7,
                "no_return_near_fraction": 0.25,
                "seed": 5,
            },
            {
                "name": "no-gaussian",
                "description": "quiet",
                "l1_m": 0.1,
                "l1_pct": 4.0,
                "within_1sigma": 0.8,
                "no_return_near_fraction": float("nan"),
                "seed": 5,
            },
        ],
    }
    text = breakdown.markdown(result)
    # 4 / 10 - 1 = -60 %.
    assert "| no-gaussian | quiet | 0.100 | 4.00 | -60% | 80.0 % | - |" in text
    assert "| as-trained | own | 0.200 | 10.00 |  | 70.0 % | 25.0 % |" in text


def test_unknown_condition_is_named() -> None:
    with pytest.raises(optics.ConfigError, match=r"unknown breakdown condition.*'dim'.*as-trained"):
        breakdown.select(["as-trained", "dim"])


def test_cli_writes_the_report(
    bright_sensitive_onnx: Path, saved_bank: Path, tmp_path: Path, capsys: Any
) -> None:
    out = tmp_path / "report"
    argv = ["eval", "breakdown", "--model", str(bright_sensitive_onnx), "--bank", str(saved_bank)]
    argv += ["--conditions", "as-trained,no-gains", "--count", "2", "--report", str(out), "--quiet"]
    assert cli.main(argv) == 0
    saved = json.loads((out / "breakdown.json").read_text())
    assert [row["name"] for row in saved["conditions"]] == ["as-trained", "no-gains"]
    assert (out / "breakdown.png").stat().st_size > 0
    assert "| no-gains |" in (out / "breakdown.md").read_text()
    bad = ["eval", "breakdown", "--model", str(bright_sensitive_onnx), "--bank", str(saved_bank)]
    assert cli.main([*bad, "--conditions", "bogus", "--report", str(out)]) != 0
    assert "unknown breakdown condition" in capsys.readouterr().err
