"""Plant tick timing in a whole lab session, beside the host's own floor (issue 9).

For each scheduling mode (SCHED_FIFO as `hil lab` asks for it, and SCHED_OTHER as a container
without the capability gets it) and each transport:

1. baseline: an empty 2 kHz `hil.core.rt.Ticker` loop (100 µs spin) in a process of its own, on the
   CPU `hil lab` gives the plant's tick, under the same priority, nothing else in the process;
   run before and after the session (its figures bracket the session's), and beside it the
   same loop in C (bench/empty_loop.c, when a C compiler exists): what the host gives any
   program in that place, so a Python loop's own share can be told from the host's;
2. the session: `hil lab --duration D` (plant, netem and controller as three processes, every
   one recording through its own recorder process, the default placement), then from the
   files: the plant's lateness, overruns, tick compute and its breakdown (receive, driver,
   send, record), netem's release error, and each recorder's drops and whether its file is
   finished.

Targets: overruns <= 0.1 % of ticks and <= 3x the empty loop's late-tick rate; lateness p99 <=
50 µs, p99.9 <= 500 µs; tick compute p99 <= 100 µs; 0 messages dropped, every file finished.

    python bench/bench_nodes.py                    # 60 s per session, tcp and zenoh, both modes
    python bench/bench_nodes.py --duration 20 --transports tcp --modes fifo
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.core.rt import plan_placement  # noqa: E402
from hil.recording.read import check_finished, read_tables  # noqa: E402

PERIOD_NS = 500_000
PRIORITY = {"fifo": (50, 40), "other": (0, 0)}  # plant, netem


def empty_loop(seconds: float, cpu: int | None, priority: int, spin_us: float) -> dict:
    """In this process: the empty Ticker loop on `cpu` at `priority` (run as a child)."""
    import gc

    from hil.core.clock import SystemClock
    from hil.core.rt import Ticker, configure_realtime

    rt = configure_realtime(priority=priority, cpu=cpu)
    gc.collect()
    gc.freeze()
    ticker = Ticker(PERIOD_NS, SystemClock(), spin_ns=int(spin_us * 1e3))
    n = int(seconds * 2000)
    late = np.zeros(n, dtype=np.int64)
    missed = 0
    for i in range(n):
        t = ticker.wait()
        late[i] = t.lateness_ns
        missed += t.skipped > 0 or t.lateness_ns > PERIOD_NS
    return {"ticks": n + int(ticker.skipped_total), "late_ticks": int(missed),
            "lateness_us": pct(late / 1e3), "realtime": rt}


def pct(a: np.ndarray) -> dict[str, float]:
    if not len(a):
        return {}
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1),
            "p99.9": round(float(p999), 1), "max": round(float(a.max()), 1)}


def baseline(seconds: float, cpu: int | None, priority: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--empty-loop", str(seconds), "--cpu",
                          str(cpu if cpu is not None else "none"), "--priority", str(priority)],
                         capture_output=True, text=True, timeout=seconds + 120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def build_c_loop(tmp: Path) -> Path | None:
    """bench/empty_loop.c, compiled: the same loop in C (None without a C compiler)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    exe = tmp / "empty_loop"
    subprocess.run([cc, "-O2", "-o", str(exe), str(Path(__file__).with_name("empty_loop.c"))],
                   check=True)
    return exe


def c_baseline(exe: Path, seconds: float, cpu: int | None, priority: int, tmp: Path) -> dict:
    """The C empty loop in the empty loop's configuration: what the host gives any program."""
    out = tmp / "c_loop.bin"
    line = subprocess.run([str(exe), str(seconds), str(-1 if cpu is None else cpu),
                           str(priority), "100", str(out)], capture_output=True, text=True,
                          timeout=seconds + 60, check=True).stdout.split()
    late = np.fromfile(out, dtype=np.int64)
    return {"ticks": int(line[0]) + int(line[1]), "late_ticks": int((late > PERIOD_NS).sum()),
            "lateness_us": pct(late / 1e3), "realtime": {"scheduler": line[2]}}


def session(transport: str, seconds: float, out: Path, mode: str) -> dict[str, Any]:
    plant_prio, netem_prio = PRIORITY[mode]
    env = dict(os.environ, HIL_PLANT_RT_PRIORITY=str(plant_prio),
               HIL_NETEM_RT_PRIORITY=str(netem_prio))
    run = subprocess.run([sys.executable, "-m", "hil", "lab", "--transport", transport,
                          "--duration", str(seconds), "--no-live", "--out", str(out)],
                         capture_output=True, text=True, env=env, timeout=seconds + 300)
    if run.returncode != 0:
        raise SystemExit(f"hil lab failed ({run.returncode}): {run.stderr[-3000:]}")
    files = sorted(out.glob("*.mcap"))
    finished, dropped = {}, {}
    for f in files:
        try:
            check_finished(f)
            finished[f.name] = True
        except Exception:
            finished[f.name] = False
            continue
        stats = read_tables(f, "/recorder/stats")["/recorder/stats"]
        dropped[f.name] = int(stats["dropped"][-1]) if len(stats) else None
    timing = read_tables(out / "plant.mcap", "/plant/timing")["/plant/timing"]
    us = {k: timing[k].astype(float) / 1e3 for k in ("lateness_ns", "compute_ns", "receive_ns",
                                                      "driver_ns", "send_ns", "record_ns")}
    ticks = int(timing["seq"][-1] - timing["seq"][0] + 1)
    overruns = int(timing["overrun"].sum())
    delay = read_tables(out / "netem.mcap", "/netem/delay")["/netem/delay"]
    sent = ~delay["dropped"].astype(bool)
    release_err = (delay["release_ns"][sent] - delay["scheduled_ns"][sent]) / 1e3
    report = json.loads((out / "summary.json").read_text())
    return {"ticks": ticks, "overruns": overruns, "overrun_rate": overruns / ticks,
            "lateness_us": pct(us["lateness_ns"]), "compute_us": pct(us["compute_ns"]),
            "breakdown_us": {k[:-3]: pct(v) for k, v in us.items()
                             if k not in ("lateness_ns", "compute_ns")},
            "release_error_us": pct(release_err), "finished": finished, "dropped": dropped,
            "watchdog_trips": report.get("watchdog", {}).get("trips"),
            "rtt": report.get("rtt", {})}


def show(name: str, base: list[dict], s: dict, c_base: list[dict]) -> None:
    late_rate = float(np.mean([b["late_ticks"] / b["ticks"] for b in base]))
    ratio = s["overrun_rate"] / late_rate if late_rate else float("inf")
    print(f"\n== {name}")
    for label, runs in (("empty loop", base), ("C empty loop", c_base)):
        for i, b in enumerate(runs):
            lb = b["lateness_us"]
            print(f"  {label} ({'before' if i == 0 else 'after'}): late ticks "
                  f"{b['late_ticks']}/{b['ticks']} = {b['late_ticks'] / b['ticks']:.4%}; "
                  f"lateness p99 {lb.get('p99')} p99.9 {lb.get('p99.9')} max {lb.get('max')} "
                  f"µs; {b['realtime'].get('scheduler')}")
    print(f"  plant: overruns {s['overruns']}/{s['ticks']} = {s['overrun_rate']:.4%} "
          f"({ratio:.2f}x the empty loop's late-tick rate); lateness p99 "
          f"{s['lateness_us']['p99']} p99.9 {s['lateness_us']['p99.9']} µs; compute p50 "
          f"{s['compute_us']['p50']} p99 {s['compute_us']['p99']} µs")
    print("  compute breakdown p50 / p99 µs: " + ", ".join(
        f"{k} {v['p50']} / {v['p99']}" for k, v in s["breakdown_us"].items()))
    print(f"  netem release error p50 {s['release_error_us'].get('p50')} p99 "
          f"{s['release_error_us'].get('p99')} µs; RTT mean {s['rtt'].get('mean_s')} s, "
          f"watchdog trips {s['watchdog_trips']}")
    print(f"  recorders: dropped {s['dropped']}; finished {s['finished']}")
    ok = (s["overrun_rate"] <= 1e-3 and ratio <= 3 and s["lateness_us"]["p99"] <= 50
          and s["lateness_us"]["p99.9"] <= 500 and s["compute_us"]["p99"] <= 100
          and all(s["finished"].values()) and not any(s["dropped"].values()))
    print(f"  targets (overruns <= 0.1 % and <= 3x, p99 <= 50 µs, p99.9 <= 500 µs, compute p99 "
          f"<= 100 µs, no drops, files finished): {'met' if ok else 'NOT met'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per session")
    ap.add_argument("--baseline-s", type=float, default=20.0, help="seconds per empty loop")
    ap.add_argument("--transports", default="tcp,zenoh")
    ap.add_argument("--modes", default="fifo,other")
    ap.add_argument("--json", help="write every figure to this file")
    ap.add_argument("--empty-loop", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--cpu", help=argparse.SUPPRESS)
    ap.add_argument("--priority", type=int, default=50, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.empty_loop:
        cpu = None if args.cpu in (None, "none") else int(args.cpu)
        print(json.dumps(empty_loop(args.empty_loop, cpu, args.priority, 100.0)))
        return 0
    placement = plan_placement("auto")
    print(f"placement: {placement.why}; load average {os.getloadavg()}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        c_loop = build_c_loop(Path(tmp))
        cpu = placement.tick_cpu

        def c_base(prio: int) -> list[dict]:
            return [c_baseline(c_loop, args.baseline_s, cpu, prio, Path(tmp))] if c_loop else []

        for mode in args.modes.split(","):
            for transport in args.transports.split(","):
                prio = PRIORITY[mode][0]
                before, c_before = baseline(args.baseline_s, cpu, prio), c_base(prio)
                s = session(transport, args.duration, Path(tmp) / f"{transport}-{mode}", mode)
                after, c_after = baseline(args.baseline_s, cpu, prio), c_base(prio)
                name = f"{transport}, {'SCHED_FIFO' if mode == 'fifo' else 'SCHED_OTHER'}"
                show(name, [before, after], s, c_before + c_after)
                results[name] = {"baseline": [before, after], "c_baseline": c_before + c_after,
                                 "session": s, "load": os.getloadavg()}
    print(f"\nload average at the end {os.getloadavg()}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
