"""``asternav eval bench``: the figures' bookkeeping against hand-made evaluations, and one
real (tiny) run through the evaluators."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from asternav import bench, cli


def fake_metrics(mean_l1_m: float) -> dict[str, Any]:
    """An evaluation whose benchtop grid is Z_F 0.5 with Z_B 1.0 and 2.0."""
    pairs = [
        {"z_f_m": 0.5, "z_b_m": 1.0, "l1_m": mean_l1_m * 0.5, "l1_pct": 1.0},
        {"z_f_m": 0.5, "z_b_m": 2.0, "l1_m": mean_l1_m * 1.5, "l1_pct": 3.0},
    ]
    return {
        "l1_m": mean_l1_m,
        "l1_pct": 10 * mean_l1_m,
        "benchtop": {"pairs": pairs, "mean_l1_m": mean_l1_m, "mean_l1_pct": 2.0},
    }


def test_margins_and_ordering_against_hand_computed_values(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Template-matching l1 of 0.2 (coded), 0.4 (open), 0.5 (pinhole): coded is
    # (0.4 - 0.2) / 0.4 = 50 % better than open and (0.5 - 0.2) / 0.5 = 60 % than pinhole.
    tm = {"coded": 0.2, "open": 0.4, "pinhole": 0.5}
    banks = {name: object() for name in tm}
    monkeypatch.setattr(bench, "_classic", lambda _o, _m, bank: fake_metrics(tm[_name(bank)]))
    monkeypatch.setattr(bench, "_model", lambda _o, _p, bank: fake_metrics(tm[_name(bank)] / 2))

    def _name(bank: object) -> str:
        return next(name for name, b in banks.items() if b is bank)

    options = bench.BenchOptions(
        models={"coded": Path("c.onnx"), "open": Path("o.onnx")}, banks=banks, progress=False
    )
    result = bench.fig6(options, lambda _label, work, *args: work(*args))
    assert result["ordering_tm"] == ["coded", "open", "pinhole"]
    assert result["coded_margin_over_open_tm"] == pytest.approx(0.5)
    assert result["coded_margin_over_pinhole_tm"] == pytest.approx(0.6)
    assert result["coded_margin_over_open_asternet"] == pytest.approx(0.5)
    assert "coded_margin_over_pinhole_asternet" not in result
    grid = result["apertures"]["coded"]["tm"]["grid"]
    assert bench._by(grid, "z_b_m") == {"1": pytest.approx(0.1), "2": pytest.approx(0.3)}
    text = bench.markdown({"seed": 1, "count": 2, "fig6": result})
    assert "coded, open, pinhole" in text
    assert "50.0% lower than open's and 60.0% lower than pinhole's" in text


def test_margin_is_relative_to_the_worse() -> None:
    assert bench.margin(0.3, 0.6) == pytest.approx(0.5)
    assert bench.margin(0.6, 0.3) == pytest.approx(-1.0)


def test_a_tiny_fig8_runs_every_method_on_the_same_frames(tmp_path: Path) -> None:
    out, report = tmp_path / "bench.json", tmp_path / "report"
    status = cli.main(
        ["eval", "bench", "--figures", "8", "--count", "2", "--benchtop-frames", "1",
         "--json", str(out), "--report", str(report), "--quiet"]
    )  # fmt: skip
    assert status == 0
    result = json.loads(out.read_text())
    assert set(result["fig8"]) == {"asternet", "tm", "multiscale", "dog"}
    for row in result["fig8"].values():
        assert 0 < row["held_out_l1_m"] < 2.5
    assert (report / "fig8.png").stat().st_size > 5_000
    assert "## Fig. 8" in (report / "report.md").read_text()


def test_bad_bench_arguments_are_named(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["eval", "bench", "--figures", "9"]) == 2
    assert "unknown ['9']" in capsys.readouterr().err
    assert cli.main(["eval", "bench", "--model", "coded=/no/such.onnx"]) == 2
    assert "/no/such.onnx" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["eval", "bench", "--model", "fisheye=m.onnx"])
