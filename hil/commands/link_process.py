"""The helper process behind a `ProcessLink`: ``python -m hil.commands.link_process RING FD SPEC``
(started by `hil.link.process.ProcessLink`, never by hand)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

from hil.link.process import serve


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.commands.link_process")
    p.add_argument("ring")
    p.add_argument("control_fd", type=int)
    p.add_argument("spec")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    try:
        return serve(args.ring, args.control_fd, json.loads(args.spec))
    except Exception as exc:  # reported on stderr: the caller's start-up fails with it
        print(f"hil process link: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
