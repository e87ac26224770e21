"""The recorder process behind a node's ring: ``python -m hil.commands.record_ring RING OUT``
(started by `hil.recording.process.RecorderProcess`; `hil.recording.service` does the work)."""

from __future__ import annotations

import argparse
import logging
import sys

from hil.core.errors import HilError
from hil.recording import service
from hil.recording.service import serve


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.commands.record_ring",
                                description=service.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ring", help="the node's ring file")
    p.add_argument("out", help="the MCAP file to write")
    p.add_argument("--node", required=True)
    p.add_argument("--flush-interval", type=float, default=0.25)
    p.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"])
    p.add_argument("--resume", metavar="FILE",
                   help="first rebuild FILE, left unfinished by a recorder process that died")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    try:
        return serve(args.ring, args.out, node=args.node, compression=args.compression,
                     flush_interval_s=args.flush_interval, resume=args.resume)
    except HilError as exc:
        print(f"hil recorder: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
