"""`hil campaign SPEC.toml`: the nonlinear loop over a design's whole uncertainty set.

Writes to --out DIR: results.parquet (one row per run: the cell's axis values, the run and its
seed, every metric of `hil sim`), summary.json (per cell: unstable fraction, overshoot,
settling and IAE percentiles; the linear theory beside it; where the loop stops settling),
boundary.png (the empirical stability boundary over two axes, the theory drawn on top), and
chunks/ (finished chunks: run it again to resume). docs/design.md, "Robustness campaigns".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.errors import ConfigError


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("campaign", help="run the nonlinear loop over an uncertainty set",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", help="campaign TOML (examples/campaigns/)")
    p.add_argument("--out", help="directory for results (default: campaigns/NAME)")
    p.add_argument("--scheduler", default="local",
                   help="local (this process, every core; default), local:N (a Dask "
                        "LocalCluster of N workers) or tcp://HOST:8786 (an existing Dask "
                        "scheduler); needs hydraulic-hil[cluster] for Dask")
    p.add_argument("--plot", metavar="X,Y", help="the two axes of boundary.png (default: the "
                                                 "gain and the delay axis)")
    p.add_argument("--no-theory", action="store_true", help="leave the linear theory out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.campaign import report
    from hil.campaign.run import cells, chunks, execute, results_table, write_results
    from hil.campaign.spec import parse_spec

    t_start = time.perf_counter()
    spec = parse_spec(args.spec)  # every error of the spec, before anything runs
    out = Path(args.out or Path("campaigns") / spec.name)
    out.mkdir(parents=True, exist_ok=True)
    plot_axes = args.plot.split(",") if args.plot else (None, None)
    if args.plot and len(plot_axes) != 2:
        raise ConfigError(f"--plot takes two axis names X,Y, got {args.plot!r}")
    try:
        report.boundary_axes(spec, *plot_axes)
        can_plot = True
    except ValueError as exc:
        if args.plot:
            raise ConfigError(str(exc)) from None
        can_plot = False
    n_cells, n_chunks = len(cells(spec)), len(chunks(spec))
    started = time.perf_counter() - t_start
    progress = None if args.no_progress or args.json else _Progress(n_cells, spec.runs)
    try:
        results = execute(spec, out, scheduler=args.scheduler,
                          progress=progress.update if progress else None)
    finally:
        if progress:
            progress.close()
    table = results_table(spec, results)
    write_results(table, out / "results.parquet")
    cells_summary = report.summary(spec, table)
    doc: dict[str, Any] = {"campaign": spec.name, "cells": n_cells, "chunks": n_chunks,
                           "runs": int(len(table["run"])), "start_up_s": started,
                           "elapsed_s": time.perf_counter() - t_start,
                           "results": str(out / "results.parquet"), "per_cell": cells_summary}
    theory = None
    if can_plot:
        ax_x, ax_y = report.boundary_axes(spec, *plot_axes)
        if ax_x.name in report.GAIN_AXES and ax_y.kind == "delay" and ax_y.numeric:
            doc["boundary"] = report.boundary(spec, table, ax_x, ax_y)
            if not args.no_theory:
                from hil.campaign.run import axis_number

                gains = np.linspace(min(axis_number(ax_x, v) for v in ax_x.values),
                                    max(axis_number(ax_x, v) for v in ax_x.values), 41)
                theory = report.theory(spec, gains)
                doc["theory"] = theory
        doc["plot"] = str(report.plot(spec, table, out / "boundary.png", x=ax_x.name,
                                      y=ax_y.name, theory_data=theory))
    (out / "summary.json").write_text(json.dumps(doc, indent=2, default=_json))
    if args.json:
        print(json.dumps(doc, indent=2, default=_json))
    else:
        _print(doc)
    return 0


def _json(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"{type(v).__name__} is not JSON serializable")


def _print(doc: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    rows = doc["per_cell"]
    table = Table(title=f"{doc['campaign']}: {doc['runs']} runs in {doc['cells']} cells "
                        f"({doc['elapsed_s']:.1f} s)")
    axes = [k for k in rows[0] if k not in ("cell", "runs", "unstable_fraction", "overshoot",
                                            "settling_time_5_s", "iae", "undamped_fraction")
            ] if rows else []
    for name in axes:
        table.add_column(name, overflow="fold")
    for name in ("unsettled", "undamped", "overshoot p50", "settling p50 (s)", "IAE p50"):
        table.add_column(name, justify="right")
    for r in rows:
        table.add_row(*(str(r[a]) for a in axes), f"{r['unstable_fraction']:.0%}",
                      f"{r['undamped_fraction']:.0%}",
                      _f(r["overshoot"]["p50"], 100, "%"), _f(r["settling_time_5_s"]["p50"]),
                      _f(r["iae"]["p50"]))
    console.print(table)
    if "boundary" in doc:
        for b in doc["boundary"]:
            d, g = b["first_unsettled_delay_s"], b["first_undamped_delay_s"]
            console.print(f"gain {b['gain']:.3g}: no longer settles (5 % band) from a round trip "
                          f"of {'-' if d is None else f'{d:.3g} s'}, stops damping out from "
                          f"{'-' if g is None else f'{g:.3g} s'}")
    if "theory" in doc:
        t, ex = doc["theory"], doc["theory"]["exact"]
        console.print(f"linear theory: exact delay margin {ex['delay_margin_nominal_s']:.3g} s "
                      f"at the nominal gain, {ex['delay_margin_worst_gain_s']:.3g} s at the "
                      f"worst gain ({ex['worst_gain']:.3g}); W_U test "
                      f"‖W_U T‖∞ = {t['wu']['peak_wu_t']:.3g} "
                      f"({'holds' if t['wu']['holds'] else 'fails'})")
    console.print(f"results: {doc['results']}; plot: {doc.get('plot', '-')}")


def _f(v: Any, scale: float = 1.0, unit: str = "") -> str:
    return "-" if v is None else f"{v * scale:.3g}{unit}"


class _Progress:
    """cells done, runs per second, ETA."""

    def __init__(self, n_cells: int, runs_per_cell: int) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self._runs_per_cell = runs_per_cell
        self._bar = Progress(TextColumn("cells"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[rate]}"), TimeRemainingColumn(),
                             transient=False)
        self._task = self._bar.add_task("campaign", total=n_cells, rate="")
        self._t0 = time.perf_counter()
        self._runs0: int | None = None
        self._bar.start()

    def update(self, done: int, total: int, runs: int) -> None:
        if self._runs0 is None:
            self._runs0 = runs
        rate = (runs - self._runs0) / max(time.perf_counter() - self._t0, 1e-9)
        self._bar.update(self._task, completed=runs // max(self._runs_per_cell, 1),
                         rate=f"{rate:,.0f} runs/s")

    def close(self) -> None:
        self._bar.stop()


def main(argv: list[str] | None = None) -> int:
    from hil.commands.main import main as hil_main

    return hil_main(["campaign", *(sys.argv[1:] if argv is None else argv)])
