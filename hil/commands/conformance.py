"""`hil conformance plant|controller`: check a target, clause by clause (docs/targets.md)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hil.conformance.links import KitError
from hil.conformance.options import Options
from hil.core.errors import ConfigError, HilError
from hil.session import limits
from hil.session.config import load_session
from hil.session.keys import parse_key


def _key(args: argparse.Namespace) -> bytes | None:
    if args.key_file:
        try:
            text = Path(args.key_file).read_text().strip()
        except OSError as e:
            raise ConfigError(f"cannot read --key-file {args.key_file}: {e.strerror}") from None
        where = f"--key-file {args.key_file}"
    else:
        text, where = os.environ.get("HIL_KEY", "").strip(), "HIL_KEY"
    return parse_key(text, where)


def _seconds(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return x


def add_arguments(p: argparse.ArgumentParser, role: str) -> None:
    p.add_argument("--transport", choices=["tcp", "zenoh"], default="tcp")
    side = p.add_mutually_exclusive_group(required=True)
    side.add_argument("--connect", metavar="ENDPOINT", help="the target listens here (tcp "
                      "HOST:PORT, zenoh tcp/HOST:PORT)")
    side.add_argument("--listen", metavar="ENDPOINT", help="the kit listens here; the target "
                      "connects")
    p.add_argument("--key-file", help="file holding the session key (hex); default $HIL_KEY")
    p.add_argument("--duration", type=_seconds, default=3.0, metavar="S",
                   help="seconds of steady driving (timing, bad frames%s); the fixed phases "
                   "add a few seconds (default 3)" % (", tracking" if role == "controller"
                                                      else ""))
    p.add_argument("--prefix", default="hil/session", help="zenoh key prefix of the session")
    p.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer")
    what = "the target's" if role == "plant" else "the kit plant's"
    p.add_argument("--watchdog", type=_seconds, metavar="S",
                   help=f"{what} watchdog time (default: the session's derived value, "
                        "hil.session.limits)" + ("; also the controller's hold time" if
                                         role == "controller" else ""))
    p.add_argument("--owner-lapse", type=_seconds, metavar="S",
                   help=f"{what} owner lapse (default: derived, 5 watchdogs)")
    p.add_argument("--echo-max-age", type=_seconds, metavar="S",
                   help=f"{what} echo age limit (default: derived)")
    p.add_argument("--config", help="session TOML whose delay model the limits derive from")
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON (- : stdout)")
    p.add_argument("--wait", type=_seconds, default=15.0, metavar="S",
                   help="how long to wait for the target to be there (default 15)")
    if role == "controller":
        p.add_argument("--expect-position", type=float, metavar="M",
                       help="the setpoint the controller should hold (e.g. 0.1 with "
                            "--profile const:0.1); without it tracking is n/a")
        p.add_argument("--position-tolerance", type=float, default=0.005, metavar="M",
                       help="how close the cylinder must settle to it (default 0.005 m)")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("conformance", help="check a foreign plant or controller target "
                       "against docs/protocol.md, clause by clause", description=__doc__)
    roles = p.add_subparsers(dest="role", metavar="ROLE", required=True)
    for role, helptext in (("plant", "play the controller against a target plant"),
                           ("controller", "play the plant (a simulated cylinder) against a "
                                          "target controller")):
        rp = roles.add_parser(role, help=helptext, description=helptext)
        add_arguments(rp, role)
        rp.set_defaults(func=run)


def options(args: argparse.Namespace) -> Options:
    session = load_session(args.config, env={}, overrides={
        "plant.watchdog_s": args.watchdog, "plant.owner_lapse_s": args.owner_lapse,
        "plant.echo_max_age_s": args.echo_max_age})
    derived = limits.describe(session)
    return Options(transport=args.transport, listen=args.listen, connect=args.connect,
                   key=_key(args), watchdog_s=derived["watchdog_s"],
                   owner_lapse_s=derived["owner_lapse_s"],
                   echo_max_age_s=derived["echo_max_age_s"], duration_s=args.duration,
                   prefix=args.prefix, zenoh_mode=args.zenoh_mode,
                   expect_position=getattr(args, "expect_position", None),
                   position_tolerance=getattr(args, "position_tolerance", 0.005),
                   wait_s=args.wait)


def run(args: argparse.Namespace) -> int:
    opts = options(args)
    try:
        if args.role == "plant":
            from hil.conformance.plant import run_plant as runner
        else:
            from hil.conformance.controller import run_controller as runner
        report = runner(opts)
    except KitError as e:
        print(f"hil conformance {args.role}: error: {e}", file=sys.stderr)
        return 2
    except HilError:
        raise
    text = report.table()
    print(text, flush=True)
    if args.json:
        data = report.to_json()
        if args.json == "-":
            print(data)
        else:
            Path(args.json).write_text(data + "\n")
    return 0 if report.passed else 1
