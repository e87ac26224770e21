"""`hil replay FILE...`: analyse a recorded session (docs/replay.md)."""

from __future__ import annotations

import argparse
import json
import shlex
from typing import Any

from hil.analysis.tables import fmt as _fmt
from hil.core.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="analyse recorded sessions (MCAP files or directories)",
                       description=__doc__)
    p.add_argument("paths", nargs="+", metavar="FILE",
                   help="MCAP recordings (one per node) or directories of them; merged")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--plot", metavar="DIR", help="write the paper's figures (PNG) here")
    p.add_argument("--csv", metavar="DIR", help="write one CSV per topic here")
    p.add_argument("--refit-design", action="store_true",
                   help="run the design method on the fitted RTT model and compare")
    p.add_argument("--resimulate", action="store_true",
                   help="re-run the offline model with the recorded reference and delays")
    p.add_argument("--rtt-quantum", type=float, default=0.0,
                   help="quantisation of the recorded RTTs for the fit (s; default 0: exact)")
    p.add_argument("--params", help="HydraulicParams TOML for --refit-design / --resimulate")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.analysis import analyse, write_csv, write_plots

    if not args.rtt_quantum >= 0:
        raise ConfigError(f"--rtt-quantum must be >= 0 s, got {args.rtt_quantum!r}")
    params = None
    if args.params:
        from hil.plant.params import HydraulicParams

        params = HydraulicParams.load(args.params)
    report = analyse(args.paths, refit=args.refit_design, resim=args.resimulate,
                     rtt_quantum=args.rtt_quantum, params=params)
    written = []
    if args.csv:
        written += write_csv(report.session, args.csv)  # type: ignore[arg-type]
    if args.plot:
        written += write_plots(report, args.plot)
    data = report.to_dict()
    if data["refit"] and args.params:
        data["refit"]["command"] += f" --params {shlex.quote(args.params)}"
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        _print_report(data)
        for path in written:
            print(f"wrote {path}")
    return 0


#: What each netem drop reason means to a reader of the report.
DROP_REASONS = {"loss": "lost (loss model)", "partition": "lost (partition)",
                "undeliverable": "not delivered: no receiver connected"}


def _drops(by_reason: dict[str, int]) -> str:
    if not by_reason:
        return "no frame dropped"
    return ", ".join(f"{DROP_REASONS.get(k, k)} {n}" for k, n in sorted(by_reason.items()))


def _print_report(d: dict[str, Any]) -> None:
    from rich.console import Console

    from hil.analysis.tables import step_table, tracking_summary
    from hil.protocol.command_gate import BY_DESIGN, split_rejections

    console = Console()
    console.print(f"[bold]hil replay[/bold]: {', '.join(d['files'])} "
                  f"({d['duration_s']:.3f} s, {sum(d['topics'].values())} messages)")
    origin = d["time_origin"]
    console.print(f"t = 0 s: the {origin['basis']}, {origin['t0_utc']} "
                  f"({origin['t0_ns']} ns); every time below counts from it")
    for node, c in ((d.get("clocks") or {}).get("nodes") or {}).items():
        console.print(f"clock of {node}: {_fmt(c['offset_s'], 1e3, 3)} ms "
                      f"± {_fmt(c['uncertainty_s'], 1e3, 3)} ms from the plant's "
                      f"({c['method']}, {c['pairs']} pairs; "
                      + ("applied)" if c["applied"] else "within its uncertainty of 0: not "
                         "applied)"))
    tr = d["tracking"]
    if tr:
        console.print(step_table(tr, f"tracking ({tr['source']}, {tr['steps']} steps)"))
        console.print(tracking_summary(tr))
    rtt = d["rtt"]
    if rtt:
        fit = rtt["fit"]
        console.print(
            f"RTT: n {rtt['n']}, mean {_fmt(rtt['mean_s'], 1e3)} ms, p50 "
            f"{_fmt(rtt['p50_s'], 1e3)} ms, p99 {_fmt(rtt['p99_s'], 1e3)} ms, max "
            f"{_fmt(rtt['max_s'], 1e3)} ms"
            + (f"; shifted gamma shape {_fmt(fit['shape'])}, scale {_fmt(fit['scale'], 1e3)} "
               f"ms, loc {_fmt(fit['loc'], 1e3)} ms, KS {_fmt(fit['ks_statistic'], 1, 3)} "
               f"(p {_fmt(fit['ks_pvalue'], 1, 3)})" if fit else ""))
    ne = d["netem"]
    if ne:
        for name in ("uplink", "downlink"):
            x = ne[name]
            console.print(f"netem {name}: n {x['n']}, mean {_fmt(x['mean_s'], 1e3)} ms, p99 "
                          f"{_fmt(x['p99_s'], 1e3)} ms, " + _drops(x["dropped_by_reason"]))
    ti = d["timing"]
    if ti:
        console.print(f"plant timing: {ti['ticks']} ticks, lateness p50 "
                      f"{_fmt(ti['lateness_p50_us'])} µs, p99 {_fmt(ti['lateness_p99_us'])} µs, "
                      f"max {_fmt(ti['lateness_max_us'])} µs, compute p99 "
                      f"{_fmt(ti['compute_p99_us'])} µs, overruns {ti['overruns']}")
    if d["watchdog"]:
        console.print(f"watchdog: {d['watchdog']['trips']} trips, "
                      f"{d['watchdog']['clears']} clears")
    if d["rejected_frames"]:
        rf = d["rejected_frames"]
        by_design, bad = split_rejections(rf["by_reason"])
        for reason, n in sorted(by_design.items()):
            console.print(f"commands {BY_DESIGN[reason]}: {n}")
        console.print("rejected frames: " + (", ".join(f"{k} {n}" for k, n in sorted(
            bad.items())) or "none"))
    if d["recorder"]:
        console.print(f"recorder drops: {d['recorder']['dropped']}")
    if d["refit"]:
        _print_refit(console, d["refit"])
    rs = d["resimulation"]
    if rs:
        console.print(f"resimulation ({rs['ticks']} ticks): position error max "
                      f"{_fmt(rs['position_error_max_m'])} m, rms "
                      f"{_fmt(rs['position_error_rms_m'])} m")
    for w in d["warnings"]:
        console.print(f"[yellow]warning[/yellow]: {w}")


def _print_refit(console: Any, rf: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title=f"design: session vs refitted RTT model (τ_nom "
                        f"{rf['tau_nom_s'] * 1e3:.2f} ms, τ_max {rf['tau_max_s'] * 1e3:.2f} ms "
                        f"= q{rf['tau_max_quantile']:g})")
    table.add_column("")
    table.add_column("session", justify="right")
    table.add_column("redesigned", justify="right")
    rows = [("kp", "kp", 1), ("ki", "ki", 1), ("kd", "kd", 1), ("b", "b", 1),
            ("tau_sp (s)", "tau_sp", 1), ("omega0 (rad/s)", "omega0", 1), ("Ms", "ms", 1)]
    margins = [("gain margin", "gain", 1), ("phase margin (deg)", "phase_deg", 1),
               ("delay margin (ms)", "delay_margin_s", 1e3),
               ("worst-gain delay margin (ms)", "delay_margin_worst_gain_s", 1e3)]
    sess, new = rf["session"] or {}, rf["redesigned"]
    for label, key, scale in rows:
        table.add_row(label, _fmt(sess.get(key), scale), _fmt(new.get(key), scale))
    for label, key, scale in margins:
        table.add_row(label, _fmt(sess.get("margins", {}).get(key), scale),
                      _fmt(new["margins"].get(key), scale))
    table.add_row("robust up to τ_max", _fmt(sess.get("robust_to_tau_max")),
                  _fmt(new["robust_to_tau_max"]))
    console.print(table)
    if rf.get("command"):
        console.print(f"the redesign from the recording: {rf['command']}", soft_wrap=True)
