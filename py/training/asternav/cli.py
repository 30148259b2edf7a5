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

    overrides: dict[str, Any] = {}
    if args.config is not None:
        try:
            text = args.config.read_text()
            loaded = tomllib.loads(text) if args.config.suffix == ".toml" else json.loads(text)
        except (OSError, ValueError) as err:
            raise optics.ConfigError(f"{args.config}: unreadable synth config: {err}") from err
        if not isinstance(loaded, dict):
            raise optics.ConfigError(f"{args.config}: a synth config must be a table/object")
        overrides = loaded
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
