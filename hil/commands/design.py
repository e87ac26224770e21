"""`hil design`: the paper's robust 2DOF PID design for a plant, as a command.

Options override the session TOML of `--config` (see `hil.design.config`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from typing import Any

from hil.core.errors import ConfigError


def register(subparsers: Any) -> None:
    """Add the `design` subcommand to the `hil` parser."""
    p = subparsers.add_parser(
        "design", help="design the robust 2DOF PID (paper Sections II-III)",
        description="Linearise the plant, fit the RTT model, maximise ki under the Ms "
                    "constraint, check margins and robust stability, choose Fn, b and F_sp.")
    src = p.add_argument_group("plant")
    src.add_argument("--config", metavar="FILE", help="session TOML ([plant], [design])")
    src.add_argument("--params", metavar="FILE", help="HydraulicParams TOML to linearise")
    src.add_argument("--num", type=float, nargs="+", metavar="C",
                     help="transfer-function numerator, highest power first")
    src.add_argument("--den", type=float, nargs="+", metavar="C",
                     help="transfer-function denominator, highest power first")
    src.add_argument("--delay", metavar="S|SPEC",
                     help="a number: the plant delay in s (default: the mean of the RTT model); "
                          "a delay spec (docs/delay-models.md, e.g. gamma:mean=0.03,min=0.01,"
                          "shape=1.73): the RTT model to design for (default: the session's "
                          "default, the paper's)")
    d = p.add_argument_group("design")
    d.add_argument("--ms", type=float, help="maximum sensitivity (default 1.1)")
    d.add_argument("--pi", action="store_true", default=None, help="PI instead of PID")
    d.add_argument("--kd-max", type=float, metavar="KD", help="upper bound on kd")
    d.add_argument("--derivative-n", type=float, metavar="N",
                   help="filter the derivative, kd s/(1 + s T_f) with T_f = kd/(N kp) (default "
                        "N = 10, applied by itself on a plant of relative degree 1)")
    d.add_argument("--derivative-tf", type=float, metavar="S",
                   help="filter the derivative with this fixed T_f in s instead")
    d.add_argument("--rtt-samples", metavar="PATH",
                   help="RTT samples: a recording (.mcap) or session folder (/link/rtt), the "
                        "folder of `hil replay --csv` (link_rtt.csv), or a CSV (its rtt_s "
                        "column, else the first; header optional)")
    d.add_argument("--rtt-quantum", type=float, metavar="S",
                   help="quantisation of the samples (default: 0 = exact for a recording's "
                        "RTTs, the paper's 0.01 s for a plain CSV)")
    d.add_argument("--tau-max-quantile", type=float, metavar="Q",
                   help="tau_max = this quantile of the RTT model (default 0.999)")
    d.add_argument("--uncertainty-delay", choices=("excess", "total"),
                   help="delay the uncertainty weight covers: tau - tau_nom (excess, default) "
                        "or tau from 0 (total, as the paper writes)")
    d.add_argument("--gain-range", type=float, nargs=2, metavar=("LO", "HI"),
                   help="plant gain factors k/k_nom to be robust against")
    d.add_argument("--omega0", type=float, help="omega0 of Fn in rad/s (default kp/(2 kd))")
    d.add_argument("--b", type=float, help="fix the set-point weight b")
    d.add_argument("--overlap", type=float, help="dead-zone overlap for the controller")
    d.add_argument("--period", type=float, metavar="S",
                   help="controller period for the discrete loop's Ms (default 0.01)")
    o = p.add_argument_group("output")
    o.add_argument("--json", action="store_true", help="print one JSON object")
    o.add_argument("--out", metavar="FILE", help="write the controller configuration (TOML)")
    o.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.design.config import load_design_config
    from hil.design.rtt import QUANTUM, fit_shifted_gamma, load_rtt_samples
    from hil.design.run import run_design
    from hil.plant.params import HydraulicParams

    kwargs: dict[str, Any] = load_design_config(args.config) if args.config else {}
    if args.params:
        kwargs.pop("num", None)
        kwargs.pop("den", None)
        kwargs["params"] = HydraulicParams.load(args.params)
    if (args.num is None) != (args.den is None):
        raise ConfigError("--num and --den go together")
    if args.num is not None:
        if args.params:
            raise ConfigError("give either --params or --num/--den, not both")
        kwargs.pop("params", None)
        kwargs["num"], kwargs["den"] = args.num, args.den
    if args.rtt_samples:
        samples = load_rtt_samples(args.rtt_samples)
        quantum = args.rtt_quantum if args.rtt_quantum is not None else (
            QUANTUM if samples.quantum is None else samples.quantum)
        kwargs["rtt_samples"] = samples.values
        kwargs["rtt_model"] = dataclasses.replace(
            fit_shifted_gamma(samples.values, quantum), source=samples.source)
    if args.delay is not None:
        try:
            kwargs["delay"] = float(args.delay)
        except ValueError:
            if args.rtt_samples:
                raise ConfigError("give the RTT model either as --delay SPEC or by "
                                  "--rtt-samples, not both") from None
            from hil.design.rtt import model_of_spec

            kwargs["rtt_model"] = model_of_spec(args.delay)
        else:
            if not (math.isfinite(kwargs["delay"]) and kwargs["delay"] >= 0):
                raise ConfigError(f"--delay must be >= 0 s, got {args.delay}")
    # A derivative filter on the command line replaces the file's, whichever form it has.
    if args.derivative_n is not None or args.derivative_tf is not None:
        kwargs.pop("derivative_n", None)
        kwargs.pop("derivative_tf", None)
    for flag, key in (("ms", "ms"), ("pi", "pi_only"), ("kd_max", "kd_max"),
                      ("rtt_quantum", "rtt_quantum"), ("tau_max_quantile", "tau_max_quantile"),
                      ("uncertainty_delay", "uncertainty_delay"), ("omega0", "omega0"),
                      ("b", "b"), ("overlap", "overlap"), ("period", "period_s"),
                      ("derivative_n", "derivative_n"), ("derivative_tf", "derivative_tf")):
        value = getattr(args, flag)
        if value is not None:
            kwargs[key] = value
    if args.gain_range is not None:
        kwargs["gain_range"] = tuple(args.gain_range)
    result = run_design(**kwargs)
    if args.out:
        result.write_controller_config(args.out)
    written = []
    if args.plots:
        from hil.design.plots import write_plots

        written = write_plots(result, args.plots)
    if args.json:
        print(json.dumps(result.to_dict(), indent=2))
    else:
        _summary(result.to_dict(), args.out, written)
    return 0


def _fmt(v: Any, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v == 0 or math.isfinite(v) and 1e-3 <= abs(v) < 1e5:
            text = f"{v:.6g}"
        else:
            text = f"{v:.4e}"
        return f"{text} {unit}".rstrip()
    if isinstance(v, list):
        return ", ".join(_fmt(x) for x in v) + (f" {unit}" if unit else "")
    return f"{v} {unit}".rstrip()


def _derivative_rows(dv: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The derivative filter and, if there is one, its cost against the alternatives."""
    if not dv["filtered"]:
        return [("", "derivative", f"ideal (T_f = 0; {dv['reason']})")]
    rule = f"T_d/{dv['n']:g}" if dv["rule"] == "td_over_n" else "fixed"
    rows = [("", "derivative filter T_f", f"{_fmt(dv['tf'], 's')} ({rule}; {dv['reason']})")]
    for key, label in (("ideal", "ideal-derivative PID"), ("pi", "PI optimum")):
        other = dv.get(key)
        if other is None:
            continue
        if "error" in other:
            rows.append(("", label, f"— ({other['error']})"))
        else:
            rows.append(("", label, f"kp {_fmt(other['kp'])}, ki {_fmt(other['ki'])}, kd "
                                    f"{_fmt(other['kd'])}: ki here ×{other['ki_ratio']:.4f}"))
    return rows


def _summary(d: dict[str, Any], out: str | None, plots: list) -> None:
    from rich.console import Console
    from rich.table import Table

    pl, de, pid, mg, rb, fi, sp = (d[k] for k in ("plant", "delay", "pid", "margins", "robust",
                                                 "filter", "setpoint"))
    rows: list[tuple[str, str, str]] = [
        ("plant", "P_nom(s)",
         f"{_fmt(pl['num'])} / ({_fmt(pl['den'])}) · e^(-{pl['delay_s']:.4g}s)"),
        ("", "b0, a1, a0", f"{_fmt(pl['b0'])}, {_fmt(pl['a1'])}, {_fmt(pl['a0'])}"),
        ("", "max deviation k, ωn, ξ",
         f"{_fmt(pl['dev_k'])}, {_fmt(pl['dev_wn'])}, {_fmt(pl['dev_zeta'])}"),
        ("", "gain range k/k_nom", f"{_fmt(pl['gain_range'])} ({pl['gain_range_source']})"),
        ("RTT", "shifted gamma", f"shape {_fmt(de['shape'])}, scale {_fmt(de['scale'], 's')}, "
                                 f"loc {_fmt(de['loc'], 's')}"),
        ("", "from", de["source"]),
        ("", "KS statistic, p", f"{_fmt(de['ks_statistic'])}, {_fmt(de['ks_pvalue'])}"),
        ("", "τ_nom, τ_max", f"{_fmt(de['tau_nom'], 's')}, {_fmt(de['tau_max'], 's')} "
                             f"(q{de['tau_max_quantile']})"),
        ("PID", "kp, ki, kd", f"{_fmt(pid['kp'])}, {_fmt(pid['ki'])}, {_fmt(pid['kd'])}"),
        ("", "Ms achieved (target)", f"{_fmt(pid['ms'])} ({_fmt(pid['ms_target'])})"),
        ("", "touches the circle at", _fmt(pid["tangency_rad_s"], "rad/s")),
        *_derivative_rows(d["derivative"]),
        ("margins", "gain", f"{_fmt(mg['gain'])} ({_fmt(mg['gain_db'], 'dB')}) at "
                            f"{_fmt(mg['phase_crossover_rad_s'], 'rad/s')}"),
        ("", "phase", f"{_fmt(mg['phase_deg'], '°')} at {_fmt(mg['crossover_rad_s'], 'rad/s')}"),
        ("", "delay margin (total)", f"{_fmt(mg['delay_margin_s'], 's')} nominal gain, "
                                     f"{_fmt(mg['delay_margin_worst_gain_s'], 's')} at gain "
                                     f"{_fmt(mg['worst_gain'])}"),
        ("robust", f"||W_U T||∞ ({rb['uncertainty_delay']})",
         f"{_fmt(rb['peak_wu_t'])} → {'holds' if rb['holds'] else 'fails'}"),
    ]
    other = "total" if rb["uncertainty_delay"] == "excess" else "excess"
    rows += [
        ("", f"||W_U T||∞ ({other})",
         f"{_fmt(rb[other]['peak_wu_t'])} → {'holds' if rb[other]['holds'] else 'fails'}"),
        ("", "best possible weight", f"{_fmt(rb['peak_bound_t'])}"),
        ("", "exact (all k, τ ≤ τ_max)",
         f"{'holds' if rb['exact_holds'] else 'fails'} (worst delay margin "
         f"{_fmt(rb['exact_worst_delay_margin_s'], 's')})"),
        ("", "paper's claim τ_max = 0.11 s",
         f"test: {_fmt(rb['paper_claim']['holds_excess'])} (excess), "
         f"{_fmt(rb['paper_claim']['holds_total'])} (total); exact: "
         f"{_fmt(rb['paper_claim']['exact_holds'])}"),
        ("2DOF", "Fn ω0, N", f"{_fmt(fi['omega0'], 'rad/s')}, {fi['n']}"),
        ("", "Ms with Fn", _fmt(fi["ms_with_filter"])),
        ("", "Ms, discrete law + ZOH", f"{_fmt(d['discrete']['ms'])} at T = "
                                        f"{_fmt(d['discrete']['period_s'], 's')}"),
        ("", "b, τ_sp", f"{_fmt(sp['b'])}, {_fmt(sp['tau_sp'], 's')}"),
        ("", "max|W| without / with F_sp", f"{_fmt(sp['mw_without_filter'])} / {_fmt(sp['mw'])}"),
        ("", "step overshoot without / with",
         f"{_fmt(sp['overshoot_without_filter'])} / {_fmt(sp['overshoot'])}"),
    ]
    table = Table(title="hil design", show_header=False)
    for _ in range(3):
        table.add_column(overflow="fold")  # 80 columns: fold a long cell, never cut it
    for row in rows:
        table.add_row(*row)
    console = Console()
    console.print(table)
    if out:
        console.print(f"controller configuration written to {out}")
    for path in plots:
        console.print(f"figure written: {path}")
    console.print(f"runtime {d['runtime_s']:.2f} s")
