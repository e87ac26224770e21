"""Several rigs on one zenoh router and one netem host (issue 17, item 2), N = 1, 2 and 4 in one
run, N = 1 first as the baseline.

Each N is one `hil lab --rigs N --router --duration D` session: one `hil zenoh-router`, and per
rig a plant, a netem and a controller, every node a client of the router (one netem process
per rig). From each rig's recordings, within the window in which every node of every rig ran
(`window_wall_ns` of the session's summary.json): the RTTs the plant measured (/link/rtt,
median and p99) and its overruns (/plant/timing, count and % of ticks); and the router's CPU
time (user + system, /proc/PID/stat) over the same window, as % of one core. Ratios are to
N = 1 of the same run (the median over rigs for RTT and overruns).

    python bench/bench_rigs.py                  # 20 s per session, N = 1, 2, 4
    python bench/bench_rigs.py --duration 30 --rigs 1,2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.recording.read import read_tables  # noqa: E402


def rig_window(plant: Path, window: list[int]) -> dict[str, Any]:
    """RTT and overruns of one rig's plant recording inside the wall-clock `window`."""
    tables = read_tables(plant, ["/link/rtt", "/plant/timing"])
    lo, hi = window
    rtt, timing = tables["/link/rtt"], tables["/plant/timing"]
    r = rtt["rtt_s"][(rtt["stamp_ns"] >= lo) & (rtt["stamp_ns"] <= hi)] if len(rtt) else \
        np.array([])
    inside = (timing["stamp_ns"] >= lo) & (timing["stamp_ns"] <= hi) if len(timing) else \
        np.array([], dtype=bool)
    ticks = int(inside.sum())
    overruns = int(np.asarray(timing["overrun"])[inside].sum()) if ticks else 0
    return {"rtt_n": int(r.size),
            "rtt_p50_ms": float(np.percentile(r, 50)) * 1e3 if r.size else None,
            "rtt_p99_ms": float(np.percentile(r, 99)) * 1e3 if r.size else None,
            "ticks": ticks, "overruns": overruns,
            "overrun_pct": 100.0 * overruns / ticks if ticks else None}


def session(n: int, seconds: float, out: Path, seed: int) -> dict[str, Any]:
    load0 = os.getloadavg()
    t = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "hil", "lab", "--rigs", str(n), "--router",
                          "--duration", str(seconds), "--no-live", "--out", str(out),
                          "--seed", str(seed)], capture_output=True, text=True,
                         timeout=seconds + 600)
    wall = time.monotonic() - t
    summary = json.loads((out / "summary.json").read_text())
    window = summary["window_wall_ns"]
    rigs = {r: rig_window(out / r / "plant.mcap", window) | {
        "watchdog_trips": fig.get("watchdog_trips"), "rejected": fig.get("rejected")}
        for r, fig in summary["rigs"].items()}
    codes = next((line for line in run.stdout.splitlines() if "exit codes" in line), "")
    return {"n": n, "exit": run.returncode, "stderr": run.stderr[-1500:], "codes": codes,
            "rigs": rigs,
            "router": summary["router"], "load_before": load0, "load_after": os.getloadavg(),
            "wall_s": wall}


def _median(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def show(results: list[dict[str, Any]]) -> None:
    base = results[0]
    b_p50 = _median([r["rtt_p50_ms"] for r in base["rigs"].values()])
    b_p99 = _median([r["rtt_p99_ms"] for r in base["rigs"].values()])
    b_ovr = _median([r["overrun_pct"] for r in base["rigs"].values()])
    b_cpu = base["router"]["cpu_fraction_of_one_core"] if base["router"] else None

    def ratio(v: float | None, b: float | None) -> str:
        return f"{v / b:.2f}×" if v is not None and b else "-"

    def f(v: float | None, fmt: str = ".1f") -> str:
        return "-" if v is None else format(v, fmt)

    print("| N | rig | RTTs (accepted commands) | RTT median (÷ N=1) | RTT p99 (÷ N=1) | plant "
          "overruns, % of ticks (÷ N=1) | watchdog trips | commands the plant rejected (whole "
          "run) | router CPU, % of one core (÷ N=1) | load avg before → after |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for res in results:
        cpu = res["router"]["cpu_fraction_of_one_core"] if res["router"] else None
        for i, (name, r) in enumerate(res["rigs"].items()):
            first = i == 0
            print(f"| {res['n'] if first else ''} | {name} | {r['rtt_n']} | "
                  f"{f(r['rtt_p50_ms'])} ms "
                  f"({ratio(r['rtt_p50_ms'], b_p50)}) | {f(r['rtt_p99_ms'])} ms "
                  f"({ratio(r['rtt_p99_ms'], b_p99)}) | {r['overruns']} of {r['ticks']}, "
                  f"{f(r['overrun_pct'], '.3f')} % ({ratio(r['overrun_pct'], b_ovr)}) | "
                  f"{r['watchdog_trips']} | "
                  + (", ".join(f"{k} {v}" for k, v in sorted((r["rejected"] or {}).items()))
                     or "0") + " | "
                  + (f"{f(None if cpu is None else cpu * 100)} % ({ratio(cpu, b_cpu)})"
                     if first else "")
                  + " | " + (f"{res['load_before'][0]:.1f} → {res['load_after'][0]:.1f}"
                             if first else "") + " |")
        if res["exit"]:
            print(f"|   | (hil lab exited {res['exit']}: {res['codes'][-400:]} "
                  f"{res['stderr'][-300:]!r}) |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per session")
    ap.add_argument("--rigs", default="1,2,4", help="the N to run, the first the baseline")
    ap.add_argument("--seed", type=int, default=17)
    ap.add_argument("--json", help="write every figure to this file")
    ap.add_argument("--keep", help="keep the sessions' recordings in this directory")
    args = ap.parse_args()
    ns = [int(x) for x in args.rigs.split(",")]
    print(f"bench_rigs: N = {ns}, {args.duration:g} s each; {os.cpu_count()} CPUs; load "
          f"average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f}", flush=True)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_rigs_") as tmp:
        root = Path(args.keep or tmp)
        for n in ns:
            res = session(n, args.duration, root / f"rigs{n}", args.seed)
            print(f"N = {n}: exit {res['exit']}, {res['wall_s']:.0f} s wall, load "
                  f"{res['load_before'][0]:.2f} → {res['load_after'][0]:.2f}", flush=True)
            results.append(res)
    show(results)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0 if all(r["exit"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
