"""The trainer: configs, a tiny run that learns, exact resumption, rank slicing."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")

from asternav import cli, configfile, optics, train  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def tiny_config(bank: Path, **overrides: Any) -> train.TrainConfig:
    settings = {
        "model.name": "lite",
        "model.lite.widths": [8, 16],
        "model.lite.convs_per_level": 1,
        "data.bank": str(bank),
        "data.train_count": 32,
        "data.val_count": 8,
        "data.width_px": 48,
        "data.height_px": 40,
        "optim.batch_size": 8,
        "optim.epochs": 4,
        "optim.lr_step_epochs": 1,
        "run.threads": 1,
        "run.log_every_steps": 1,
        "run.progress": False,
        "run.tensorboard": False,
        **overrides,
    }
    values: dict[str, Any] = {}
    for key, value in settings.items():
        configfile.set_dotted(values, key, value)
    config = configfile.from_dict(train.TrainConfig, values)
    train.validate(config)
    return config


def read_metrics(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open(newline="") as file:
        return list(csv.DictReader(file))


def test_defaults_are_the_papers_recipe() -> None:
    config = train.TrainConfig()
    assert config.model.name == "asternet"
    assert (config.optim.lr, config.optim.batch_size, config.optim.epochs) == (1e-3, 32, 50)
    assert (config.optim.lr_step_epochs, config.optim.lr_gamma) == (10, 0.5)
    assert config.data.train_count == 100_000


def test_the_shipped_model_was_trained_on_the_lite_recipe() -> None:
    # `make model` trains configs/asternet-lite.toml on the default coded bank; the shipped
    # model's saved config must be exactly what that resolves to, or the command does not
    # reproduce it.
    recipe = train.load_config(
        REPO / "configs" / "asternet-lite.toml", ["data.bank=out/banks/coded"]
    )
    shipped = train.load_config(REPO / "models" / "asternet-lite.config.toml")
    assert train.config_differences(recipe, shipped) == []


@pytest.mark.parametrize(
    "name", ["asternet.toml", "asternet-lite.toml", "smoke.toml", "aperture-study.toml"]
)
def test_shipped_configs_load(name: str) -> None:
    config = train.load_config(REPO / "configs" / name)
    assert config.model.name in ("asternet", "lite")


def test_asternet_config_is_the_default_recipe() -> None:
    loaded = train.load_config(REPO / "configs" / "asternet.toml")
    defaults = train.TrainConfig()
    assert (loaded.model, loaded.optim, loaded.run) == (
        defaults.model,
        defaults.optim,
        defaults.run,
    )
    assert train.config_differences(loaded, defaults) == ["data.num_workers"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[model]\nnmae = 'lite'\n", "unknown key.*model.nmae"),
        ("[optim]\nlr = 'fast'\n", "optim.lr: expected a number"),
        ("[optim]\nbatch_size = 3.5\n", "optim.batch_size: expected an integer"),
        ("[run]\nprogress = 1\n", "run.progress: expected true or false"),
        ("[trainer]\nx = 1\n", "unknown key.*trainer"),
        ("[data]\nseed = 1000003\n", "data.seed"),
        ("[data.synth]\nno_such_field = 1\n", "no_such_field"),
        ("[optim]\nno_return_depth_m = 3.0\n", r"optim.no_return_depth_m.*\(0.4, 2.75\).*3.0"),
        ("[optim]\nno_return_depth_m = -1.0\n", "optim.no_return_depth_m"),
        ("[optim]\nno_return_weight = 0.0\n", "optim.no_return_weight must be > 0"),
        ("[optim\n", "unreadable TOML"),
    ],
)
def test_bad_configs_are_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(optics.ConfigError, match=message):
        train.load_config(path)


def test_saved_config_round_trips(tmp_path: Path) -> None:
    config = train.load_config(
        REPO / "configs" / "asternet-lite.toml", ["data.synth.alpha=[0.1, 0.9]", "run.seed=3"]
    )
    text = configfile.to_toml(configfile.to_dict(config), header="test")
    path = tmp_path / "config.toml"
    path.write_text(text)
    assert train.load_config(path) == config


def test_ranks_get_disjoint_slices_of_the_same_global_batches(saved_bank: Path) -> None:
    config = tiny_config(saved_bank, **{"data.train_count": 40})
    single = train._epoch_batches(config, 3, train._Ranks(0, 1, 0))
    parts = [train._epoch_batches(config, 3, train._Ranks(r, 2, r)) for r in range(2)]
    assert len(single) == 5
    for b, whole in enumerate(single):
        assert set(parts[0][b]).isdisjoint(parts[1][b])
        assert parts[0][b] + parts[1][b] == whole
    assert train._epoch_batches(config, 3, train._Ranks(0, 1, 0)) == single
    assert train._epoch_batches(config, 4, train._Ranks(0, 1, 0)) != single
    resampled = tiny_config(saved_bank, **{"data.resample_each_epoch": True})
    epoch2 = {i for b in train._epoch_batches(resampled, 2, train._Ranks(0, 1, 0)) for i in b}
    assert epoch2 == set(range(64, 96))


def test_validation_and_test_seeds_are_never_training_seeds(saved_bank: Path) -> None:
    prepared = train._prepare_data(tiny_config(saved_bank, **{"data.seed": 7}))
    assert prepared.train.seed == 7
    assert prepared.val is not None
    assert prepared.val.seed == 7 + train.VALIDATION_SEED_OFFSET
    assert train.TEST_SEED_OFFSET > train.VALIDATION_SEED_OFFSET
    with pytest.raises(optics.ConfigError, match=r"data\.seed"):
        tiny_config(saved_bank, **{"data.seed": train.VALIDATION_SEED_OFFSET})


def test_tiny_run_lowers_the_loss_and_writes_a_run_folder(tmp_path: Path, saved_bank: Path) -> None:
    run = tmp_path / "run"
    # One batch of 8 images, revisited every step, so its loss must fall.
    settings = {"data.train_count": 8, "optim.epochs": 20, "optim.lr_step_epochs": 10}
    config = tiny_config(saved_bank, **settings)
    summary = train.train(config, run)
    assert summary["step"] == 20
    assert summary["stopped"] == "done"
    assert {p.name for p in run.iterdir()} >= {
        "config.toml",
        "ckpt.pt",
        "best.pt",
        "metrics.csv",
        "summary.json",
    }
    rows = read_metrics(run)
    losses = [float(r["loss"]) for r in rows if r["split"] == "train"]
    assert len(losses) == 20
    assert max(losses[-3:]) < min(losses[:3]) - 0.2, str(losses)
    val = [r for r in rows if r["split"] == "val"]
    assert [int(r["step"]) for r in val] == list(range(1, 21))
    lrs = [float(r["lr"]) for r in rows if r["split"] == "train"]
    assert lrs[0] == pytest.approx(1e-3)
    assert lrs[-1] == pytest.approx(1e-3 / 2)
    checkpoint = train.load_checkpoint(run / "ckpt.pt")
    assert checkpoint["progress"]["step"] == 20
    assert checkpoint["train_config"] == config
    assert checkpoint["seeds"]["validation"] == train.VALIDATION_SEED_OFFSET
    assert train.load_config(run / "config.toml") == config
    with pytest.raises(optics.ConfigError, match="--resume"):
        train.train(config, run)


def test_resume_continues_bit_for_bit(tmp_path: Path, saved_bank: Path) -> None:
    # Straight through 6 steps (an epoch is 4, so this crosses an epoch end and an LR
    # step) against 3 steps, a new process state, and a resume to 6.
    straight = tmp_path / "straight"
    train.train(tiny_config(saved_bank, **{"run.max_steps": 6}), straight)
    split = tmp_path / "split"
    train.train(tiny_config(saved_bank, **{"run.max_steps": 3}), split)
    torch.manual_seed(12345)  # whatever the process did in between must not matter
    train.train(tiny_config(saved_bank, **{"run.max_steps": 6}), split, resume=True)
    a = train.load_checkpoint(straight / "ckpt.pt")
    b = train.load_checkpoint(split / "ckpt.pt")
    assert a["progress"]["step"] == b["progress"]["step"] == 6
    for name, tensor in a["model"].items():
        assert torch.equal(tensor, b["model"][name]), name
    for state_a, state_b in zip(
        a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True
    ):
        for key in state_a:
            assert torch.equal(state_a[key], state_b[key]), key
    assert a["scheduler"] == b["scheduler"]
    train_rows = lambda run: [  # noqa: E731
        (r["step"], r["loss"], r["l1_m"]) for r in read_metrics(run) if r["split"] == "train"
    ]
    assert train_rows(straight) == train_rows(split)


def test_resume_refuses_a_different_recipe(tmp_path: Path, saved_bank: Path) -> None:
    run = tmp_path / "run"
    train.train(tiny_config(saved_bank, **{"run.max_steps": 1}), run)
    with pytest.raises(optics.ConfigError, match=r"optim\.lr"):
        train.train(tiny_config(saved_bank, **{"optim.lr": 5e-4}), run, resume=True)
    with pytest.raises(optics.ConfigError, match="no such checkpoint"):
        train.train(tiny_config(saved_bank), tmp_path / "nothing", resume=True)


def test_bank_outside_the_depth_range_is_refused(saved_bank: Path, tmp_path: Path) -> None:
    config = tiny_config(saved_bank, **{"model.depth_max_m": 2.0})
    with pytest.raises(optics.ConfigError, match="strictly inside"):
        train.train(config, tmp_path / "run")


def test_cli_trains_resumes_and_reports_config_errors(
    tmp_path: Path, saved_bank: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "smoke"
    args = ["train", "--config", str(REPO / "configs" / "smoke.toml"), "--out", str(run)]
    sets = ["--set", f"data.bank={saved_bank}", "--set", "run.progress=false"]
    assert cli.main([*args, *sets, "--set", "run.max_steps=2"]) == 0
    assert "step 2 of" in capsys.readouterr().out
    assert cli.main(["train", "--resume", str(run), "--set", "run.max_steps=3"]) == 0
    assert "step 3 of" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[optim]\nlearning_rate = 1.0\n")
    assert cli.main(["train", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "asternav: error:" in capsys.readouterr().err
    assert cli.main(["train", "--out", str(tmp_path / "y")]) == 2
    assert "--config" in capsys.readouterr().err


def test_torchrun_with_two_cpu_ranks(tmp_path: Path, saved_bank: Path) -> None:
    if not torch.distributed.is_available():
        pytest.skip("torch.distributed is not available")
    run = tmp_path / "ddp"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    command += ["--nproc-per-node", "2", "-m", "asternav.cli", "train"]
    command += ["--config", str(REPO / "configs" / "smoke.toml"), "--out", str(run)]
    command += ["--set", f"data.bank={saved_bank}", "--set", "run.progress=false"]
    command += [
        "--set",
        "run.max_steps=3",
        "--set",
        "run.threads=1",
        "--set",
        "run.log_every_steps=1",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", RAYON_NUM_THREADS="1")
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    checkpoint = train.load_checkpoint(run / "ckpt.pt")
    assert checkpoint["progress"]["step"] == 3
    rows = read_metrics(run)
    assert [r["step"] for r in rows if r["split"] == "train"] == ["1", "2", "3"]
