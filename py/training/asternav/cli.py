"""The ``asternav`` console command."""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from asternav import optics

DEFAULT_TELEMETRY_ENDPOINT = "tcp/127.0.0.1:7447"


def _depths(text: str) -> list[float]:
    """Parses ``0.5,0.75,1.0`` or ``START:STOP:STEP`` (inclusive stop)."""
    try:
        if ":" in text:
            start, stop, step = (float(p) for p in text.split(":"))
            if step <= 0:
                raise ValueError("step must be > 0")
            count = round((stop - start) / step) + 1
            return [round(start + i * step, 9) for i in range(count)]
        return [float(p) for p in text.split(",")]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"bad depth list {text!r}: {err}") from err


def _bank_simulate(args: argparse.Namespace) -> int:
    bank = optics.simulate_bank(args.aperture, model=args.psf_model, depths_m=args.depths)
    bank.save(args.out, overwrite=args.overwrite)
    print(
        f"wrote {len(bank.depths_m)} depths ({bank.images.shape[2]}x{bank.images.shape[1]} px, "
        f"{args.aperture}, {args.psf_model}) to {args.out}  sha256 {bank.sha256[:16]}"
    )
    if args.sheet is not None:
        _draw(bank, args.sheet)
    return 0


def _bank_import(args: argparse.Namespace) -> int:
    bank = optics.import_bank(args.dir)
    depths = ", ".join(f"{z:g}" for z in bank.depths_m)
    print(
        f"valid bank: {len(bank.depths_m)} images of {bank.images.shape[2]}x"
        f"{bank.images.shape[1]} px at {depths} m; sha256 {bank.sha256}"
    )
    return 0


def _bank_show(args: argparse.Namespace) -> int:
    _draw(optics.load_bank(args.dir), args.out)
    return 0


def _draw(bank: optics.Bank, out: Path) -> None:
    from asternav import contact_sheet

    out.parent.mkdir(parents=True, exist_ok=True)
    contact_sheet.draw(bank, out)
    print(f"wrote contact sheet {out}")


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be >= 1")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from err
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _part(text: str) -> tuple[int, int]:
    """Parses ``J/N``: this process writes shard i when i % N == J."""
    try:
        index, count = (int(p) for p in text.split("/"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"bad part {text!r}: expected J/N, e.g. 0/4") from err
    if not 0 <= index < count:
        raise argparse.ArgumentTypeError(f"bad part {text!r}: need 0 <= J < N")
    return index, count


def _synth_config(args: argparse.Namespace) -> dict[str, Any]:
    from asternav import data

    overrides = {} if args.config is None else _synth_config_overrides(args.config)
    return data.synth_config(args.preset, **overrides)


def _generate(args: argparse.Namespace) -> int:
    from asternav import contact_sheet, data, shards

    if args.out is None and args.preview is None:
        raise optics.ConfigError("nothing to do: give --out DIR, --preview PNG, or both")
    bank = optics.load_bank(args.bank)
    generator = data.Generator(bank, _synth_config(args))
    if args.out is not None:
        shards.write_dataset(
            generator,
            args.out,
            count=args.count,
            seed=args.seed,
            start=args.start,
            shard_size=args.shard_size,
            dtype=args.dtype,
            part=args.part,
            bank_path=str(args.bank.resolve()),
            threads=args.threads,
            progress=not args.quiet,
        )
        done = shards.open_dataset(args.out, require_complete=False)
        print(
            f"{args.out}: {done.count} of {args.count} samples in {len(done.shards)} shards"
            + (f", {len(done.missing)} shards left to other parts" if done.missing else "")
        )
    if args.preview is not None:
        count = min(args.preview_count, args.count)
        batch = generator.generate(
            seed=args.seed, start=args.start, count=count, threads=args.threads
        )
        args.preview.parent.mkdir(parents=True, exist_ok=True)
        depths = generator.depths_m
        contact_sheet.draw_samples(
            batch,
            args.preview,
            depth_range_m=(min(depths), max(depths)),
            first_index=args.start,
            title=f"seed {args.seed}, samples {args.start}..{args.start + count - 1}, "
            f"bank {bank.sha256[:12]}",
        )
        print(f"wrote preview {args.preview}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from asternav import train

    if args.resume is not None and args.out is not None and args.resume != args.out:
        raise optics.ConfigError("give either --resume RUN_DIR or --out RUN_DIR, not both")
    if args.resume is not None:
        config_path = args.config if args.config is not None else args.resume / "config.toml"
        run_dir = args.resume
    else:
        if args.config is None:
            raise optics.ConfigError("a new run needs --config FILE (see configs/)")
        config_path = args.config
        run_dir = args.out if args.out is not None else Path("runs") / args.config.stem
    config = train.load_config(config_path, args.set)
    summary = train.train(config, run_dir, resume=args.resume is not None)
    best = summary["best_val_l1_pct"]
    print(
        f"{run_dir}: step {summary['step']} of {summary['total_steps']} ({summary['stopped']}); "
        + (f"best validation % l1 {best:.2f} at step {summary['best_step']}" if best else "")
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from asternav import export

    result = export.export(
        args.checkpoint,
        args.out,
        height=args.height,
        width=args.width,
        bank_path=args.bank,
        focus_distance_m=args.focus_distance_m,
        references=args.references,
    )
    parity = ", ".join(f"{k} {v:.2g}" for k, v in result.parity.items())
    print(
        f"wrote {result.model}, {result.model_b1.name}, {result.sidecar.name}, "
        f"{result.references.name}/ ({result.metadata['input_width']}x"
        f"{result.metadata['input_height']} px); ONNX Runtime vs torch: {parity}"
    )
    return 0


def _eval(args: argparse.Namespace) -> int:
    from asternav import evaluate

    overrides = {} if args.synth_config is None else _synth_config_overrides(args.synth_config)
    if (args.model is None) == (args.classic is None):
        raise optics.ConfigError("give exactly one of --model M.onnx and --classic METHOD")
    if args.frames_like is not None and args.classic is None:
        raise optics.ConfigError("--frames-like goes with --classic (a model's own frames)")
    if args.bank is None:
        raise optics.ConfigError("asternav eval needs --bank DIR (the PSF bank to evaluate on)")
    bank = optics.load_bank(args.bank)
    common: dict[str, Any] = {
        "count": args.count,
        "synth_overrides": overrides,
        "batch_size": args.batch_size,
        "benchtop_frames": args.benchtop_frames,
        "threads": args.threads,
        "progress": not args.quiet,
    }
    if args.model is not None:
        result = evaluate.evaluate_model(
            args.model, bank, seed=args.seed, allow_other_bank=args.any_bank, **common
        )
    else:
        seed = evaluate.DEFAULT_TEST_SEED if args.seed is None else args.seed
        result = evaluate.evaluate_classic(
            args.classic, bank, seed=seed, frames_like=args.frames_like, **common
        )
    metrics = result.metrics
    if args.json is not None:
        evaluate.write_json(metrics, args.json)
    if args.report is not None:
        evaluate.write_report(result, args.report)
    bench = metrics.get("benchtop")
    print(
        f"{metrics['model']}: l1 {metrics['l1_m']:.4f} m, % l1 {metrics['l1_pct']:.2f} on "
        f"{metrics['count']} frames of seed {metrics['seed']}"
        + (f"; benchtop mean % l1 {bench['mean_l1_pct']:.2f}" if bench else "")
        + (f"; wrote {args.json}" if args.json is not None else "")
        + (f" and {args.report}/" if args.report is not None else "")
    )
    return 0


def _eval_soak(args: argparse.Namespace) -> int:
    from asternav import soak

    options = soak.SoakOptions(
        minutes=args.minutes,
        seed=args.seed,
        backend=args.backend,
        config=args.config,
        window_s=args.window,
        binary=args.binary,
        progress=not args.quiet,
    )
    result = soak.run(options, args.json, args.report)
    print(
        f"soak {result['minutes']:.1f} min: RSS {result['rss_start_mb']:.1f} -> "
        f"{result['rss_end_mb']:.1f} MB (peak {result['rss_max_mb']:.1f}), heap "
        f"{result['anon_growth_mb']:+.1f} MB, missed ticks "
        f"{result['missed_tick_pct']:.3f} %, p99 {result['p99_latency_ms']:.1f} ms, "
        f"{result['setpoints']} setpoints, log {result['log_bytes']} bytes"
    )
    return 0


def _eval_flight(args: argparse.Namespace) -> int:
    from asternav import flight

    options = flight.FlightOptions(
        scenes=args.scene,
        runs=args.runs,
        seed=args.seed,
        sitl=args.sitl,
        true_depth=args.true_depth,
        backend=args.backend,
        model=args.model,
        config=args.config,
        max_time_s=args.max_time,
        flight_params=args.flight_params,
        binary=args.binary,
        progress=not args.quiet,
        faults=args.fault,
        pacing=args.pacing,
    )
    result = flight.run(options, args.json, args.report)
    for name, scene in result["scenes"].items():
        failures = ", ".join(f"{count} {reason}" for reason, count in scene["failures"].items())
        print(
            f"{name}: {scene['successes']}/{scene['runs']} "
            f"(traversability {scene['traversability']:.2f})"
            + (f"; {failures}" if failures else "")
        )
    print(
        f"all: {result['successes']}/{result['runs']} ({result['success_rate']:.1%}), "
        f"{result['mode']}, {result['backend']}, real-time factor {result['real_time_factor']:.2f}"
    )
    return 0


def _sensor_region(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    if not (sep and width.isdigit() and height.isdigit() and int(width) and int(height)):
        raise argparse.ArgumentTypeError(
            f"expected WIDTHxHEIGHT in pixels, e.g. 2028x1520, got {text!r}"
        )
    return int(width), int(height)


def _aperture_model(text: str) -> tuple[str, Path]:
    aperture, sep, path = text.partition("=")
    if not sep or aperture not in ("coded", "open", "pinhole") or not path:
        raise argparse.ArgumentTypeError(
            f"expected APERTURE=M.onnx (coded/open/pinhole), got {text!r}"
        )
    return aperture, Path(path)


def _study_apertures(args: argparse.Namespace) -> int:
    from asternav import study

    options = study.StudyOptions(
        config=args.config,
        out=args.out,
        seeds=args.seeds,
        apertures=[a.strip() for a in args.apertures.split(",") if a.strip()],
        overrides=args.set,
        psf_model=args.psf_model,
        sensor_roi_px=args.sensor_roi,
        focus_distance_m=args.focus_distance,
        count=args.count,
        benchtop_frames=args.benchtop_frames,
        threads=args.threads,
        progress=not args.quiet,
    )
    summary = study.run(options)
    print(study.markdown(summary), end="")
    return 0


def _eval_breakdown(args: argparse.Namespace) -> int:
    from asternav import breakdown

    if not args.model.is_file():
        raise optics.ConfigError(f"--model {args.model}: no such file")
    names = None if args.conditions is None else [n.strip() for n in args.conditions.split(",")]
    result = breakdown.breakdown(
        args.model,
        optics.load_bank(args.bank),
        names=names,
        seed=args.seed,
        count=args.count,
        threads=args.threads,
        progress=not args.quiet,
    )
    breakdown.write_report(result, args.report)
    print(breakdown.markdown(result), end="")
    print(f"wrote {args.report}/breakdown.{{md,json,png}}")
    return 0


def _eval_bench(args: argparse.Namespace) -> int:
    from asternav import bench

    models = dict(args.model) if args.model else {"coded": Path("models/asternet-lite.onnx")}
    for aperture, path in models.items():
        if not path.is_file():
            raise optics.ConfigError(f"--model {aperture}={path}: no such file")
    figures = [f.strip() for f in args.figures.split(",")]
    unknown = set(figures) - {"6", "7", "8", "10"}
    if unknown:
        raise optics.ConfigError(f"--figures: unknown {sorted(unknown)} (choose from 6,7,8,10)")
    from asternav import evaluate

    options = bench.BenchOptions(
        models=models,
        seed=evaluate.DEFAULT_TEST_SEED if args.seed is None else args.seed,
        count=args.count,
        benchtop_frames=args.benchtop_frames,
        figures=figures,
        threads=args.threads,
        progress=not args.quiet,
    )
    result = bench.run(options)
    bench.write(result, args.json, args.report)
    print(bench.markdown(result), end="")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from asternav import evaluate

    runs = []
    for path in args.metrics:
        try:
            runs.append(json.loads(path.read_text()))
        except (OSError, ValueError) as err:
            raise optics.ConfigError(f"{path}: unreadable metrics JSON: {err}") from err
        if not {"l1_m", "l1_pct", "count", "seed"} <= set(runs[-1]):
            raise optics.ConfigError(f"{path}: not written by asternav eval --json")
    table = evaluate.comparison_markdown(runs)
    print(table, end="")
    if args.markdown is not None:
        args.markdown.write_text(table)
    if args.plot is not None:
        evaluate.draw_comparison(runs, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _telemetry(args: argparse.Namespace) -> int:
    from asternav import telemetry

    connect = args.connect if args.connect or args.listen else [DEFAULT_TELEMETRY_ENDPOINT]
    summary = telemetry.subscribe(
        connect=connect,
        listen=args.listen,
        prefix=args.prefix,
        save_depth=args.save_depth,
        count=args.count,
        duration_s=args.duration,
        json_lines=args.json,
    )
    counts = ", ".join(f"{n} {topic}" for topic, n in summary.received.items())
    print(
        f"asternav telemetry: {counts} in {summary.elapsed_s:.1f} s "
        f"({summary.rejected} rejected, {summary.dropped} dropped)"
        + (f"; saved {len(summary.saved)} PNGs in {args.save_depth}" if summary.saved else "")
        + ("; interrupted" if summary.interrupted else ""),
        file=sys.stderr,
    )
    depth = summary.received["depth"]
    if args.count is not None and depth < args.count and not summary.interrupted:
        raise telemetry.TelemetryError(
            f"got {depth} of {args.count} depth frames in {args.duration:g} s"
        )
    return 0


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from err
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _synth_config_overrides(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
        loaded = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (OSError, ValueError) as err:
        raise optics.ConfigError(f"{path}: unreadable synth config: {err}") from err
    if not isinstance(loaded, dict):
        raise optics.ConfigError(f"{path}: a synth config must be a table/object")
    return loaded


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(prog="asternav", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    bank = commands.add_parser("bank", help="simulate, import and inspect PSF banks")
    bank_commands = bank.add_subparsers(dest="bank_command", required=True)

    simulate = bank_commands.add_parser("simulate", help="render a bank from the optics model")
    simulate.add_argument(
        "--aperture",
        default="coded",
        help=f"one of {', '.join(optics.APERTURES)} or a mask PNG (default: coded)",
    )
    simulate.add_argument("--out", type=Path, required=True, help="bank folder to write")
    simulate.add_argument(
        "--psf-model", choices=["geometric", "wave"], default="geometric", help="PSF physics"
    )
    simulate.add_argument(
        "--depths",
        type=_depths,
        default=None,
        help="wall depths in metres: 0.5,1.0,... or START:STOP:STEP (default 0.5:2.5:0.25)",
    )
    simulate.add_argument("--overwrite", action="store_true", help="replace an existing bank")
    simulate.add_argument("--sheet", type=Path, default=None, help="also draw a contact sheet")
    simulate.set_defaults(run=_bank_simulate)

    imported = bank_commands.add_parser(
        "import", help="validate a folder of captures and complete its manifest"
    )
    imported.add_argument("dir", type=Path)
    imported.set_defaults(run=_bank_import)

    show = bank_commands.add_parser("show", help="draw a bank's contact sheet")
    show.add_argument("dir", type=Path)
    show.add_argument("--out", type=Path, required=True, help="PNG to write")
    show.set_defaults(run=_bank_show)

    generate = commands.add_parser(
        "generate", help="write a sharded synthetic training dataset and/or a preview grid"
    )
    generate.add_argument("--bank", type=Path, required=True, help="PSF bank folder")
    generate.add_argument(
        "--count", type=_positive_int, default=1000, help="samples (default 1000)"
    )
    generate.add_argument(
        "--out", type=Path, default=None, help="dataset folder to write or resume"
    )
    generate.add_argument(
        "--seed", type=_non_negative_int, default=0, help="dataset seed (default 0)"
    )
    generate.add_argument(
        "--start", type=_non_negative_int, default=0, help="index of the first sample (default 0)"
    )
    generate.add_argument(
        "--preset",
        choices=["default", "paper"],
        default="default",
        help="generator config to start from: training default or the paper's (default: default)",
    )
    generate.add_argument(
        "--config", type=Path, default=None, help="JSON or TOML file of SynthConfig overrides"
    )
    generate.add_argument(
        "--shard-size", type=_positive_int, default=256, help="samples per shard (default 256)"
    )
    generate.add_argument("--dtype", choices=["float32", "float16"], default="float32")
    generate.add_argument(
        "--part",
        type=_part,
        default=(0, 1),
        help="J/N: write every N-th shard from J (default 0/1)",
    )
    generate.add_argument("--threads", type=_positive_int, default=None, help="default: all cores")
    generate.add_argument("--preview", type=Path, default=None, help="PNG grid of samples to write")
    generate.add_argument(
        "--preview-count", type=_positive_int, default=8, help="samples in the preview (default 8)"
    )
    generate.add_argument("--quiet", action="store_true", help="no progress bar")
    generate.set_defaults(run=_generate)

    trainer = commands.add_parser(
        "train", help="train AsterNet (needs the train extra: pip install asternav[train])"
    )
    trainer.add_argument(
        "--config", type=Path, default=None, help="training config TOML (see configs/)"
    )
    trainer.add_argument(
        "--out", type=Path, default=None, help="run folder to create (default runs/CONFIG_NAME)"
    )
    trainer.add_argument(
        "--resume",
        type=Path,
        default=None,
        help="continue the run in this folder exactly where its last checkpoint left it",
    )
    trainer.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set data.seed=1 --set optim.lr=5e-4 (repeatable)",
    )
    trainer.set_defaults(run=_train)

    exporter = commands.add_parser(
        "export", help="export a checkpoint to ONNX (dynamic and batch-1) with parity checks"
    )
    exporter.add_argument("--checkpoint", type=Path, required=True, help="RUN/ckpt.pt or best.pt")
    exporter.add_argument("--out", type=Path, required=True, help="model file M.onnx to write")
    exporter.add_argument("--height", type=_positive_int, default=None, help="default: bank's")
    exporter.add_argument("--width", type=_positive_int, default=None, help="default: bank's")
    exporter.add_argument(
        "--bank", type=Path, default=None, help="the run's bank folder, if it has moved"
    )
    exporter.add_argument(
        "--focus-distance-m", type=float, default=None, help="for captured banks only"
    )
    exporter.add_argument(
        "--references", type=_positive_int, default=4, help="reference frames (default 4)"
    )
    exporter.set_defaults(run=_export)

    evaluator = commands.add_parser(
        "eval", help="evaluate an ONNX model on held-out synthetic frames (no torch needed)"
    )
    evaluator.add_argument("--model", type=Path, default=None, help="M.onnx")
    evaluator.add_argument(
        "--classic",
        choices=["tm", "multiscale", "dog"],
        default=None,
        help="evaluate a classical method instead of a model (the paper's Fig. 8 comparison)",
    )
    evaluator.add_argument(
        "--frames-like",
        type=Path,
        default=None,
        help="with --classic: draw the frames from the generator config this M.onnx was "
        "trained with (the same frames as evaluating it with the same seed and overrides)",
    )
    evaluator.add_argument("--bank", type=Path, default=None, help="PSF bank folder (required)")
    evaluator.add_argument(
        "--seed",
        type=_non_negative_int,
        default=None,
        help="generator seed (default: the model's test seed, train seed + 2,000,006)",
    )
    evaluator.add_argument("--count", type=_positive_int, default=512, help="frames (default 512)")
    evaluator.add_argument("--json", type=Path, default=None, help="metrics JSON to write")
    evaluator.add_argument(
        "--report", type=Path, default=None, help="folder for report.md and PNG plots"
    )
    evaluator.add_argument(
        "--synth-config",
        type=Path,
        default=None,
        help="JSON/TOML SynthConfig overrides on top of the model's training generator config",
    )
    evaluator.add_argument(
        "--benchtop-frames",
        type=_non_negative_int,
        default=4,
        help="frames per (Z_F, Z_B) pair of the benchtop layout (default 4; 0 = skip)",
    )
    evaluator.add_argument(
        "--batch-size", type=_positive_int, default=8, help="frames per inference call"
    )
    evaluator.add_argument("--threads", type=_positive_int, default=None, help="ORT threads")
    evaluator.add_argument(
        "--any-bank", action="store_true", help="allow a bank other than the model's"
    )
    evaluator.add_argument("--quiet", action="store_true", help="no progress bar")
    evaluator.set_defaults(run=_eval)
    evaluations = evaluator.add_subparsers(
        dest="evaluation", metavar="{flight,bench,soak,breakdown}"
    )
    flights = evaluations.add_parser(
        "flight",
        help="closed-loop flights in the simulator: Table I (needs `make sim`)",
        description="Flies the preset scenes (or scene files) with the runtime's perception and "
        "planner in-process, or with the unmodified asternav-onboard in the loop (--sitl), and "
        "reports the success rate per scene, the failure reasons and top-down trajectories.",
    )
    flights.add_argument(
        "--scene",
        action="append",
        required=True,
        help="forest1, forest2, boxes, dark-objects, all, or a scene file; repeatable",
    )
    flights.add_argument("--runs", type=_positive_int, default=30, help="flights per scene (30)")
    flights.add_argument(
        "--seed",
        type=_non_negative_int,
        default=0,
        help="a preset's layout and flight i's noise, drift, gusts and start (seed + i)",
    )
    flights.add_argument("--sitl", action="store_true", help="software in the loop")
    flights.add_argument(
        "--true-depth",
        action="store_true",
        help="plan on the renderer's true depth instead of the backend's estimate: the "
        "planner's and vehicle's failures apart from perception's (not with --sitl)",
    )
    flights.add_argument(
        "--fault",
        action="append",
        default=[],
        help="with --sitl, a fault KIND[:PARAM]@START[+DURATION] in every flight; repeatable "
        "(see asternav-sim flight --help)",
    )
    flights.add_argument(
        "--pacing",
        choices=["real-time", "lockstep"],
        default=None,
        help="with --sitl, how the simulator keeps time with the runtime: real-time (default; a "
        "late plan flies a tick late, as on a drone) or lockstep (each tick waits for the plan "
        "of the frame before it, so the flights are the in-process mode's at any machine load)",
    )
    flights.add_argument("--backend", choices=["asternet", "dog"], default=None)
    flights.add_argument("--model", type=Path, default=None, help="AsterNet ONNX model")
    flights.add_argument(
        "--config", type=Path, default=None, help="asternav-onboard config to fly (TOML)"
    )
    flights.add_argument(
        "--max-time", type=_positive_float, default=None, help="longest flight, s (90)"
    )
    flights.add_argument(
        "--flight-params",
        type=Path,
        default=None,
        help="TOML overriding the flight and vehicle parameters, e.g. [vehicle] drift_sd_mps = 0 "
        "(the keys: the 'flight' object of the simulator's JSON record)",
    )
    flights.add_argument("--binary", type=Path, default=None, help="the asternav-sim binary")
    flights.add_argument("--json", type=Path, default=None, help="summary JSON to write")
    flights.add_argument("--report", type=Path, default=None, help="report folder to write")
    flights.add_argument("--quiet", action="store_true", help="no progress bar")
    flights.set_defaults(run=_eval_flight)
    benchtop = evaluations.add_parser(
        "bench",
        help="the paper's benchtop figures 6, 7, 8 and 10 on simulated banks",
        description="Apertures (Fig. 6), Z_F/Z_B/focus distance (Fig. 7), methods (Fig. 8) and "
        "emitter pose (Fig. 10), as Markdown and PNG plots.",
    )
    benchtop.add_argument(
        "--model",
        type=_aperture_model,
        action="append",
        default=None,
        metavar="APERTURE=M.onnx",
        help="an AsterNet per aperture, repeatable (default coded=models/asternet-lite.onnx)",
    )
    benchtop.add_argument(
        "--seed",
        type=_non_negative_int,
        default=None,
        help="generator seed (default: the shipped model's held-out test seed)",
    )
    benchtop.add_argument("--count", type=_positive_int, default=32, help="frames per evaluation")
    benchtop.add_argument(
        "--benchtop-frames", type=_positive_int, default=2, help="frames per (Z_F, Z_B) pair"
    )
    benchtop.add_argument("--figures", default="6,7,8,10", help="which figures (6,7,8,10)")
    benchtop.add_argument("--threads", type=_positive_int, default=None, help="ORT threads")
    benchtop.add_argument("--json", type=Path, default=None, help="numbers JSON to write")
    benchtop.add_argument("--report", type=Path, default=None, help="report folder to write")
    benchtop.add_argument("--quiet", action="store_true", help="no progress bar")
    benchtop.set_defaults(run=_eval_bench)
    soak = evaluations.add_parser(
        "soak",
        help="minutes of software-in-the-loop flight: memory, missed ticks, p99 over time",
        description="Flies the four preset scenes in turn with the unmodified asternav-onboard "
        "in the loop for --minutes, sampling its resident memory and stats, and writes the "
        "soak's figures (rss_start_mb, rss_end_mb, missed_tick_pct, p99_latency_ms, the p99 "
        "per window, log volume, setpoints).",
    )
    soak.add_argument("--minutes", type=_positive_float, required=True, help="how long to fly")
    soak.add_argument("--json", type=Path, default=None, help="figures JSON to write")
    soak.add_argument("--report", type=Path, default=None, help="Markdown report to write")
    soak.add_argument("--seed", type=_non_negative_int, default=0, help="layouts and flights")
    soak.add_argument("--backend", choices=["asternet", "dog"], default=None)
    soak.add_argument(
        "--config", type=Path, default=None, help="asternav-onboard config to fly (TOML)"
    )
    soak.add_argument(
        "--window", type=_positive_float, default=60.0, help="window for p99 over time, s (60)"
    )
    soak.add_argument("--binary", type=Path, default=None, help="the asternav-sim binary")
    soak.add_argument("--quiet", action="store_true", help="no progress bar")
    soak.set_defaults(run=_eval_soak)
    breakdown = evaluations.add_parser(
        "breakdown",
        help="a model's held-out error with one property of the frames changed at a time",
        description="Evaluates one model on the same held-out seed under each condition "
        "(reflectivity bands, noise, brightness gains, the paper's generator), each one set of "
        "SynthConfig overrides on its training generator config, and writes breakdown.md, "
        "breakdown.json and breakdown.png.",
    )
    breakdown.add_argument("--model", type=Path, required=True, help="M.onnx")
    breakdown.add_argument("--bank", type=Path, required=True, help="the model's PSF bank folder")
    breakdown.add_argument(
        "--conditions", default=None, help="comma-separated condition names (default: all)"
    )
    breakdown.add_argument(
        "--seed", type=_non_negative_int, default=None, help="held-out seed (the model's test seed)"
    )
    breakdown.add_argument(
        "--count", type=_positive_int, default=128, help="frames per condition (128)"
    )
    breakdown.add_argument("--threads", type=_positive_int, default=None, help="ORT threads")
    breakdown.add_argument("--report", type=Path, required=True, help="report folder to write")
    breakdown.add_argument("--quiet", action="store_true", help="no progress bar")
    breakdown.set_defaults(run=_eval_breakdown)

    studies = commands.add_parser(
        "study", help="experiments that train several models (needs the train extra)"
    )
    study_commands = studies.add_subparsers(dest="study", required=True)
    apertures = study_commands.add_parser(
        "apertures",
        help="train one recipe on the coded, open and pinhole banks, several seeds each",
        description="Trains the recipe on each aperture's bank with --seeds seeds and reports "
        "the mean and sd of the held-out, benchtop and unseen-emitter-pose l1 per aperture, "
        "and the coded camera's margins (study.md, study.json, study.png in --out). An "
        "interrupted study resumes where it stopped.",
    )
    apertures.add_argument(
        "--config",
        type=Path,
        required=True,
        help="training recipe TOML (configs/aperture-study.toml)",
    )
    apertures.add_argument("--out", type=Path, required=True, help="study folder")
    apertures.add_argument(
        "--seeds",
        type=_non_negative_int,
        default=3,
        help="networks trained per aperture (3; 0: template matching alone)",
    )
    apertures.add_argument(
        "--apertures", default="coded,open,pinhole", help="which (default coded,open,pinhole)"
    )
    apertures.add_argument(
        "--psf-model", choices=["geometric", "wave"], default="geometric", help="PSF model"
    )
    apertures.add_argument(
        "--count", type=_positive_int, default=64, help="frames per measurement (64)"
    )
    apertures.add_argument(
        "--benchtop-frames", type=_positive_int, default=2, help="frames per (Z_F, Z_B) pair"
    )
    apertures.add_argument(
        "--sensor-roi",
        type=_sensor_region,
        default=None,
        metavar="WIDTHxHEIGHT",
        help="native sensor pixels read out, centred, binned to the same working frame "
        "(default: the whole sensor, 4056x3040)",
    )
    apertures.add_argument(
        "--focus-distance",
        type=_positive_float,
        default=None,
        metavar="M",
        help="focus the lens at M metres (default 0.5, the bank's nearest plane); inside the "
        "bank's 0.5-2.5 m it puts depths on both sides of focus",
    )
    apertures.add_argument("--threads", type=_positive_int, default=None, help="ORT threads")
    apertures.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="recipe override"
    )
    apertures.add_argument("--quiet", action="store_true", help="no progress bar")
    apertures.set_defaults(run=_study_apertures)

    compare = commands.add_parser(
        "compare", help="table and bar chart of several `asternav eval --json` results"
    )
    compare.add_argument("metrics", type=Path, nargs="+", help="metrics JSON files")
    compare.add_argument("--markdown", type=Path, default=None, help="table to write")
    compare.add_argument("--plot", type=Path, default=None, help="PNG bar chart to write")
    compare.set_defaults(run=_compare)

    watcher = commands.add_parser(
        "telemetry",
        help="watch the onboard runtime's Zenoh telemetry (needs the onboard extra)",
        description="Subscribes to PREFIX/depth, /cmd, /state and /stats (docs/telemetry.md); "
        "prints one line per stats message and per change of state, and saves depth frames.",
    )
    watcher.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_TELEMETRY_ENDPOINT} "
        "unless --listen is given)",
    )
    watcher.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on"
    )
    watcher.add_argument("--prefix", default="asternav", help="key prefix (default asternav)")
    watcher.add_argument(
        "--save-depth",
        type=Path,
        default=None,
        metavar="DIR",
        help="save each depth frame as DIR/depth_SEQUENCE.png (16-bit, millimetres)",
    )
    watcher.add_argument(
        "--count", type=_positive_int, default=None, metavar="N", help="exit after N depth frames"
    )
    watcher.add_argument(
        "--duration", type=_positive_float, default=None, metavar="S", help="exit after S seconds"
    )
    watcher.add_argument(
        "--json", action="store_true", help='one JSON line per message: {"topic", "data"}'
    )
    watcher.set_defaults(run=_telemetry)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``asternav`` command."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except optics.AsterNavError as err:
        print(f"asternav: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
