"""The ``asternav`` console command, run as a user would."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


def asternav(*args: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "asternav"
    assert exe.is_file(), "the asternav console command is not installed beside python"
    return subprocess.run(
        [str(exe), *args], capture_output=True, text=True, timeout=120, check=False
    )


def test_simulate_import_show(tmp_path: Path) -> None:
    out = tmp_path / "pinhole"
    done = asternav(
        "bank", "simulate", "--aperture", "pinhole", "--out", str(out), "--depths", "0.75:1.25:0.25"
    )
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.glob("*.png")) == [
        "00_z0.750m.png",
        "01_z1.000m.png",
        "02_z1.250m.png",
    ]
    done = asternav("bank", "import", str(out))
    assert done.returncode == 0, done.stderr
    assert "valid bank: 3 images of 384x288 px" in done.stdout
    sheet = tmp_path / "sheet.png"
    done = asternav("bank", "show", str(out), "--out", str(sheet))
    assert done.returncode == 0, done.stderr
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["bank", "simulate", "--aperture", "nope.png", "--out", "x"], "nope.png"),
        (["bank", "show", "no-such-bank", "--out", "x.png"], "missing manifest"),
        (["bank", "import", "no-such-bank"], "missing manifest"),
    ],
)
def test_errors_are_one_line_and_nonzero(tmp_path: Path, args: list[str], message: str) -> None:
    done = asternav(*[a if a != "x" else str(tmp_path / "x") for a in args])
    assert done.returncode == 2
    assert message in done.stderr
    assert done.stderr.count("\n") == 1
    assert "Traceback" not in done.stderr


def test_bad_depth_list_is_a_usage_error() -> None:
    done = asternav("bank", "simulate", "--out", "x", "--depths", "1.0:0.5")
    assert done.returncode == 2
    assert "depth" in done.stderr


def test_generate_dataset_and_preview(tmp_path: Path, saved_bank: Path) -> None:
    out, preview = tmp_path / "ds", tmp_path / "preview.png"
    args = ["generate", "--bank", str(saved_bank), "--count", "6", "--shard-size", "4"]
    done = asternav(*args, "--out", str(out), "--preview", str(preview), "--preview-count", "4")
    assert done.returncode == 0, done.stderr
    assert "6 of 6 samples in 2 shards" in done.stdout
    assert preview.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "generate" in done.stderr  # the progress bar
    again = asternav(*args, "--out", str(out), "--quiet")
    assert again.returncode == 0, again.stderr
    clash = asternav(*args, "--out", str(out), "--seed", "1")
    assert clash.returncode == 2
    assert "already holds a different dataset" in clash.stderr


def test_generate_with_a_config_file(tmp_path: Path, saved_bank: Path) -> None:
    config = tmp_path / "synth.toml"
    config.write_text("alpha = [0.5, 1.0]\nwidth_px = 64\nheight_px = 48\n")
    out = tmp_path / "ds"
    done = asternav(
        "generate", "--bank", str(saved_bank), "--count", "2", "--out", str(out),
        "--config", str(config), "--preset", "paper", "--quiet",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    manifest = (out / "dataset.json").read_text()
    assert '"alpha": [\n      0.5,\n      1.0\n    ]' in manifest
    bad = tmp_path / "bad.toml"
    bad.write_text("alpha = [2.0, 1.0]\n")
    done = asternav("generate", "--bank", str(saved_bank), "--preview", str(tmp_path / "p.png"),
                    "--config", str(bad))  # fmt: skip
    assert done.returncode == 2
    assert "alpha" in done.stderr
    assert done.stderr.count("\n") == 1
