"""The C reference target's tick beside the Python plant's, in one run (issue 10).

`targets/c/example_plant` is the "real board" baseline: a C99 2 kHz loop on absolute deadlines
(clock_nanosleep TIMER_ABSTIME, no spin), the same overrun rule as plant_node (a tick done
after the next deadline, or whole periods skipped). Each round runs, on the same CPU at the
same SCHED_FIFO priority, each driven over TCP by a real `hil controller` on the other CPU:

1. the empty `hil.core.rt.Ticker` loop (bench_nodes' baseline: nothing else in the process);
2. `hil plant` (recording, its link in its helper process);
3. `example_plant` (no recording: a board's loop), sleeping to each deadline;
4. `example_plant --spin-us 100`: sleeping to 100 µs before it and spinning the rest, as the
   Python plant does by default (so the two differ only in what runs in the tick).

Rounds alternate, so a noisy moment of the shared host hits all three alike; medians over
rounds are reported, with the empty loop as the ratio's baseline.

    python bench/bench_c_target.py                  # 3 rounds of 30 s
    python bench/bench_c_target.py --rounds 1 --duration 10
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_nodes import baseline, pct  # noqa: E402

from hil.link import free_tcp_port  # noqa: E402
from hil.recording.read import read_tables  # noqa: E402

PRIORITY = 50
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]


def build(out: Path) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise SystemExit("no C compiler (cc or gcc) on PATH")
    exe = out / "example_plant"
    c = ROOT / "targets" / "c"
    subprocess.run([cc, *CFLAGS, "-o", str(exe), str(c / "example_plant.c"),
                    str(c / "hil_wire.c"), "-lm"], check=True)
    return exe


def controller(port: int, seconds: float, env: dict[str, str], cpu: int) -> subprocess.Popen:
    return subprocess.Popen(
        ["taskset", "-c", str(cpu), sys.executable, "-m", "hil", "controller",
         "--transport", "tcp", "--connect", f"127.0.0.1:{port}", "--duration", str(seconds)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def python_plant(seconds: float, out: Path, env: dict[str, str], cpu: int, other: int) -> dict:
    port = free_tcp_port()
    rec = out / "plant.mcap"
    plant = subprocess.Popen(
        [sys.executable, "-m", "hil", "plant", "--transport", "tcp", "--listen",
         f"127.0.0.1:{port}", "--duration", str(seconds + 2), "--rt-priority", str(PRIORITY),
         "--cpu", str(cpu), "--record", str(rec)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)  # it listens (start-up, its helper and recorder processes)
    ctrl = controller(port, seconds, env, other)
    ctrl.wait(timeout=seconds + 60)
    _, err = plant.communicate(timeout=seconds + 60)
    if plant.returncode != 0:
        raise SystemExit(f"hil plant failed ({plant.returncode}): {err[-2000:]}")
    timing = read_tables(rec, "/plant/timing")["/plant/timing"]
    ticks = int(timing["seq"][-1] - timing["seq"][0] + 1)
    overruns = int(timing["overrun"].sum())
    return {"ticks": ticks, "overruns": overruns, "overrun_rate": overruns / ticks,
            "lateness_us": pct(timing["lateness_ns"].astype(float) / 1e3)}


def c_plant(exe: Path, seconds: float, out: Path, env: dict[str, str], cpu: int,
            other: int, spin_us: float) -> dict:
    port = free_tcp_port()
    stats = out / "c_stats.json"
    plant = subprocess.Popen(
        [str(exe), "--listen", f"127.0.0.1:{port}", "--duration", str(seconds + 2),
         "--rt-priority", str(PRIORITY), "--cpu", str(cpu), "--spin-us", str(spin_us),
         "--stats-json", str(stats)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    ctrl = controller(port, seconds, env, other)
    ctrl.wait(timeout=seconds + 60)
    _, err = plant.communicate(timeout=seconds + 60)
    if plant.returncode != 0:
        raise SystemExit(f"example_plant failed ({plant.returncode}): {err[-2000:]}")
    final = json.loads(stats.read_text())["final"]
    return {"ticks": final["ticks"], "overruns": final["overruns"],
            "overrun_rate": final["overruns"] / final["ticks"],
            "lateness_us": final["lateness_us"], "accepted": final["accepted"]}


def med(rows: list[dict], key: str, sub: str | None = None) -> float:
    vals = [r[key][sub] if sub else r[key] for r in rows]
    return float(np.median([v for v in vals if v is not None]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--cpu", type=int, default=1, help="the tick's CPU (default 1)")
    p.add_argument("--json", help="also write the results here")
    a = p.parse_args()
    other = 0 if a.cpu != 0 else 1
    env = dict(os.environ, HIL_KEY=secrets.token_hex(32))
    results: dict[str, list[dict[str, Any]]] = {"empty loop": [], "hil plant": [],
                                                 "C plant, sleep": [], "C plant, spin 100": []}
    with tempfile.TemporaryDirectory(prefix="bench-c-") as tmp:
        exe = build(Path(tmp))
        for r in range(a.rounds):
            results["empty loop"].append(baseline(a.duration, a.cpu, PRIORITY))
            d = Path(tmp) / f"py{r}"
            d.mkdir()
            results["hil plant"].append(python_plant(a.duration, d, env, a.cpu, other))
            for name, spin in (("C plant, sleep", 0.0), ("C plant, spin 100", 100.0)):
                results[name].append(c_plant(exe, a.duration, Path(tmp), env, a.cpu, other, spin))
            print(f"round {r + 1}/{a.rounds} done", file=sys.stderr)
    for row in results["empty loop"]:
        row["overrun_rate"] = row["late_ticks"] / row["ticks"]
    base = med(results["empty loop"], "overrun_rate")
    print(f"{a.rounds} round(s) of {a.duration:g} s, tick CPU {a.cpu}, SCHED_FIFO {PRIORITY}, "
          f"controller over TCP on CPU {other}; medians over rounds")
    print(f"{'':20} {'overruns':>9} {'x empty':>8} {'late p50':>9} {'p99':>7} {'p99.9':>7} "
          f"{'max':>8}  (us)")
    for name, rows in results.items():
        rate = med(rows, "overrun_rate")
        ratio = f"{rate / base:.2f}" if base > 0 else "-"
        print(f"{name:20} {rate * 100:8.4f}% {ratio:>8} {med(rows, 'lateness_us', 'p50'):9.1f} "
              f"{med(rows, 'lateness_us', 'p99'):7.1f} {med(rows, 'lateness_us', 'p99.9'):7.1f} "
              f"{med(rows, 'lateness_us', 'max'):8.1f}")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
