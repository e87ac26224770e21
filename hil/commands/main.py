"""The `hil` console command.

Subcommands are not imported here: each registers itself through the `hil.commands` entry-point
group (pyproject.toml), so node packages can add theirs (`hil plant`, …) without `hil`
importing them. A registration is `register(subparsers) -> None`; it adds a parser whose
`func(args) -> int` runs the command.
"""

from __future__ import annotations

import argparse
import logging
import sys

from hil import __version__
from hil.core import plugins
from hil.core.errors import HilError

ENTRY_POINT_GROUP = "hil.commands"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil", description="Hardware-in-the-loop stack for remote hydraulic control."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(plugins.installed(ENTRY_POINT_GROUP).values(), key=lambda e: e.name):
        try:
            ep.load()(sub)
        except Exception as exc:  # a broken plug-in must not take every other command down
            print(f"hil: command {ep.name!r} unavailable ({ep.value}): {exc}", file=sys.stderr)
    return parser


NODE_COMMANDS = frozenset({"plant", "controller", "netem"})


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # A node's log is its record of what happened (peers, owners, authentication): INFO.
    base = logging.INFO if args.command in NODE_COMMANDS else logging.WARNING
    logging.basicConfig(
        level=max(base - 10 * args.verbose, logging.DEBUG),
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except HilError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
