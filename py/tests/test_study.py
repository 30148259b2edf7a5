"""``asternav study apertures``: the statistics against hand-computed values, and one
tiny real study that trains, measures, resumes and refuses a changed recipe."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from asternav import cli, evaluate, optics, study, train

REPO = Path(__file__).resolve().parents[2]
DEPTHS_M = [0.75, 1.5, 2.5]


def fake_run(aperture: str, seed: int, l1_m: float) -> dict[str, Any]:
    return {
        "aperture": aperture,
        "seed": seed,
        "held_out_l1_m": l1_m,
        "held_out_l1_pct": 100 * l1_m,
        "benchtop_l1_m": 2 * l1_m,
        "unseen_pose_l1_m": 3 * l1_m,
        "unseen_pose_l1_pct": 300 * l1_m,
        "train_steps": 10,
        "train_wall_s": 60.0,
        "best_val_l1_pct": 50.0,
    }


def test_summary_against_hand_computed_values() -> None:
    # coded 0.1, 0.2, 0.3: mean 0.2, sample sd sqrt((0.01 + 0 + 0.01) / 2) = 0.1.
    # open 0.4, 0.5, 0.6: mean 0.5, sd 0.1; coded is (0.5 - 0.2) / 0.5 = 60 % lower, and
    # the gap 0.3 exceeds 0.1 + 0.1. pinhole 0.15, 0.25, 0.35: mean 0.25, 20 % lower, but
    # the gap 0.05 is within 0.1 + 0.1.
    values = {"coded": [0.1, 0.2, 0.3], "open": [0.4, 0.5, 0.6], "pinhole": [0.15, 0.25, 0.35]}
    runs = [fake_run(a, s, v) for a, vs in values.items() for s, v in enumerate(vs)]
    summary = study.summarise(runs)
    coded = summary["apertures"]["coded"]
    assert coded["seeds"] == [0, 1, 2]
    assert coded["held_out_l1_m"] == pytest.approx({"mean": 0.2, "sd": 0.1})
    assert coded["benchtop_l1_m"] == pytest.approx({"mean": 0.4, "sd": 0.2})
    assert coded["unseen_pose_l1_pct"] == pytest.approx({"mean": 60.0, "sd": 30.0})
    over_open = summary["coded_margin_over"]["open"]["held_out_l1_m"]
    over_pinhole = summary["coded_margin_over"]["pinhole"]["held_out_l1_m"]
    assert over_open == {"margin": pytest.approx(0.6), "apart": True}
    assert over_pinhole == {"margin": pytest.approx(0.2), "apart": False}
    assert summary["ordering_held_out"] == ["coded", "pinhole", "open"]
    # Template matching: coded 0.3 m against open 0.6 m is 50 % lower.
    readings = {"coded": {"held_out_l1_m": 0.3}, "open": {"held_out_l1_m": 0.6}}
    text = study.markdown(
        {
            "recipe": "r.toml",
            "psf_model": "geometric",
            "sensor_roi_px": [2028, 1520],
            "focus_distance_m": 1.25,
            "count": 2,
            "test_seed": 7,
            "unseen_emitter_shift_mm": [1, 2, 3],
            "unseen_emitter_rotation_deg": [4, 5, 6],
            "template_matching": {
                "apertures": readings,
                "coded_margin_over": {"open": {"held_out_l1_m": 0.5}},
            },
            "runs": runs,
            **summary,
        }
    )
    assert "a centred 2028x1520 px region read out, focused at 1.25 m" in text
    assert "Coded against open (how much lower coded's error is): held-out l1 +50.0%." in text
    assert "| coded | 0.200 ± 0.100 | 20.0 ± 10.0 |" in text
    assert "| open | +60.0% |" in text
    assert "| pinhole | +20.0% (within noise) |" in text


def test_one_seed_has_no_spread_to_compare() -> None:
    summary = study.summarise([fake_run("coded", 0, 0.3), fake_run("open", 0, 0.6)])
    assert summary["apertures"]["coded"]["held_out_l1_m"] == {"mean": 0.3, "sd": 0.0}
    assert summary["coded_margin_over"]["open"]["held_out_l1_m"] == {
        "margin": pytest.approx(0.5),
        "apart": None,
    }


def tiny(out: Path, **changes: Any) -> study.StudyOptions:
    options = {
        "config": REPO / "configs" / "smoke.toml",
        "out": out,
        "seeds": 1,
        "apertures": ("coded", "pinhole"),
        "count": 2,
        "benchtop_frames": 1,
        "depths_m": DEPTHS_M,
        "progress": False,
    }
    return study.StudyOptions(**{**options, **changes})


def test_a_tiny_study_trains_measures_resumes_and_refuses_another_recipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "study"
    summary = study.run(tiny(out))
    assert [(r["aperture"], r["seed"]) for r in summary["runs"]] == [("coded", 0), ("pinhole", 0)]
    for run in summary["runs"]:
        folder = out / "runs" / f"{run['aperture']}-seed0"
        assert (folder / "model.onnx").is_file()
        assert (folder / "best.pt").is_file()
        for key, _, unit in study.METRICS:
            assert 0 < run[key] < (250 if unit == "%" else 2.5), key
    # The study's held-out figure is what `asternav eval` gives for the same model and seed.
    coded_run = summary["runs"][0]
    reference = evaluate.evaluate_model(
        out / "runs" / "coded-seed0" / "model.onnx",
        optics.load_bank(out / "banks" / "coded"),
        seed=evaluate.DEFAULT_TEST_SEED,
        count=2,
        benchtop_frames=1,
    ).metrics
    assert coded_run["held_out_l1_m"] == pytest.approx(reference["l1_m"])
    assert coded_run["benchtop_l1_m"] == pytest.approx(reference["benchtop"]["mean_l1_m"])
    nominal = optics.load_bank(out / "banks" / "coded")
    unseen = optics.load_bank(out / "banks" / "coded-unseen-pose")
    assert nominal.sha256 != unseen.sha256
    matched = evaluate.evaluate_classic(
        "tm", nominal, seed=evaluate.DEFAULT_TEST_SEED, count=2, benchtop_frames=1
    ).metrics
    tm = summary["template_matching"]
    assert tm["apertures"]["coded"]["held_out_l1_m"] == pytest.approx(matched["l1_m"])
    pinhole_l1 = tm["apertures"]["pinhole"]["held_out_l1_m"]
    assert tm["coded_margin_over"]["pinhole"]["held_out_l1_m"] == pytest.approx(
        (pinhole_l1 - matched["l1_m"]) / pinhole_l1
    )
    assert json.loads((out / "study.json").read_text())["runs"] == summary["runs"]
    assert "| pinhole |" in (out / "study.md").read_text()
    assert (out / "study.png").stat().st_size > 5_000

    def no_training(*_args: Any, **_kwargs: Any) -> None:
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(train, "train", no_training)
    assert study.run(tiny(out))["runs"] == summary["runs"]
    with pytest.raises(optics.ConfigError, match=r"another recipe \(optim.lr differ"):
        study.run(tiny(out, overrides=["optim.lr=0.01"]))


def test_no_seeds_measures_template_matching_alone(tmp_path: Path) -> None:
    summary = study.run(tiny(tmp_path / "study", seeds=0))
    assert summary["runs"] == []
    assert set(summary["template_matching"]["apertures"]) == {"coded", "pinhole"}
    assert not (tmp_path / "study" / "runs").exists()
    text = (tmp_path / "study" / "study.md").read_text()
    assert "# Aperture study: template matching" in text
    assert "## AsterNet" not in text


def test_a_bank_that_is_not_the_simulated_one_is_refused(
    tmp_path: Path, small_bank: optics.Bank
) -> None:
    out = tmp_path / "study"
    small_bank.save(out / "banks" / "coded")
    with pytest.raises(optics.ConfigError, match="banks/coded holds bank"):
        tiny(out, depths_m=None).bank("coded")


def test_a_sensor_region_is_read_out_at_the_same_working_size(tmp_path: Path) -> None:
    _, bank = tiny(tmp_path, sensor_roi_px=(2028, 1520), depths_m=[1.0]).bank("coded")
    sensor = bank.manifest["spec"]["camera"]["sensor"]
    assert (sensor["full_width_px"], sensor["full_height_px"]) == (2028, 1520)
    assert bank.images.shape[1:] == (288, 384)
    with pytest.raises(optics.ConfigError, match="5000x3040 does not fit the 4056x3040 px"):
        tiny(tmp_path, sensor_roi_px=(5000, 3040)).bank("coded")


def test_the_focus_distance_reaches_the_banks(tmp_path: Path) -> None:
    options = tiny(tmp_path, focus_distance_m=1.25, depths_m=[1.0])
    _, bank = options.bank("coded")
    assert bank.manifest["spec"]["camera"]["lens"]["focus_distance_m"] == 1.25
    _, nominal = tiny(tmp_path / "nominal", depths_m=[1.0]).bank("coded")
    # 1.0 m is 0.2 dioptre from a 1.25 m focus and 1.0 dioptre from 0.5 m: blur circles a
    # fifth as wide hold each dot's light on about a twenty-fifth of the pixels.
    assert bank.images.max() > 4 * nominal.images.max()


def test_bad_study_arguments_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = str(REPO / "configs" / "smoke.toml")
    args = ["study", "apertures", "--config", config, "--out", str(tmp_path), "--quiet"]
    assert cli.main([*args, "--apertures", "coded,fisheye"]) == 2
    assert "got coded, fisheye" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main([*args, "--seeds", "-1"])
    with pytest.raises(SystemExit):
        cli.main([*args, "--sensor-roi", "2028"])
    assert "expected WIDTHxHEIGHT" in capsys.readouterr().err
