"""`hil recover FILE -o OUT`: rebuild a readable, indexed recording from a damaged one."""

from __future__ import annotations

import argparse
import sys

from hil.recording.recover import recover, report_json


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the `recover` subcommand (entry point of the `hil.commands` group)."""
    parser = subparsers.add_parser(
        "recover",
        help="rebuild a valid, indexed MCAP file from one whose writer was killed",
        description=(
            "Rebuild a valid, indexed MCAP file (summary, footer) from a recording whose writer "
            "was killed or that was cut short, keeping every complete message, and report what "
            "was kept and what was lost."
        ),
    )
    add_arguments(parser)
    parser.set_defaults(func=run)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="the damaged recording")
    parser.add_argument("-o", "--output", metavar="OUT", required=True, help="file to write")
    parser.add_argument(
        "--compression",
        choices=("zstd", "lz4", "none"),
        default="zstd",
        help="chunk compression of OUT (default: zstd)",
    )
    parser.add_argument("-f", "--force", action="store_true", help="overwrite OUT if it exists")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    """Recover; print the report. Exit code 0 (errors raise HilError: exit code 2)."""
    report = recover(args.file, args.output, compression=args.compression, overwrite=args.force)
    if args.json:
        print(report_json(report))
    else:
        print(f"{args.file} -> {args.output}")
        print(report.describe())
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run `hil recover` alone (`python -m hil.commands.recover FILE -o OUT`)."""
    from hil.core.errors import HilError

    parser = argparse.ArgumentParser(prog="hil recover")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except HilError as exc:
        print(f"hil recover: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
