"""The ``asternav`` console command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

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
