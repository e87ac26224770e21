"""Soak: a long `hil lab` session with the memory of every process sampled (issues 8 and 9).

Runs `hil lab --duration S` (default 600 s), samples the resident memory of the plant, netem
and controller processes and of their helpers (each node's recorder process, the plant's link
process) every 10 s from /proc, and at the end reads the plant's recording: overruns and
lateness over the whole run and per minute,
memory growth from the first minute to the end (target <= 5 %), ticks per second in the
first and the last minute (no drift), and whether /plant/state is complete (gap-free seq,
one sample per tick). Run: `python bench/bench_soak.py [--duration 600] [--transport zenoh]`.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.recording.read import read_tables, recording_info  # noqa: E402

NODES = {"plant_node": "plant", "netem": "netem", "controller_node": "controller"}


def rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _children(parent: int) -> list[tuple[int, str]]:
    out = subprocess.run(["ps", "-o", "pid=,args=", "--ppid", str(parent)], capture_output=True,
                         text=True).stdout
    return [(int(pid), args) for pid, _, args in
            (line.strip().partition(" ") for line in out.splitlines())]


def children(parent: int) -> dict[str, int]:
    """The lab's nodes and their helper processes, by name (plant, plant-recorder,
    plant-link, netem, netem-recorder, controller, controller-recorder)."""
    found = {}
    for pid, args in _children(parent):
        for module, name in NODES.items():
            if f"-m {module}" in args:
                found[name] = pid
                for sub, sub_args in _children(pid):
                    if "hil.commands.record_ring" in sub_args:
                        found[f"{name}-recorder"] = sub
                    elif "hil.commands.link_process" in sub_args:
                        found[f"{name}-link"] = sub
    return found


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--transport", choices=["zenoh", "tcp"], default="zenoh")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "soak"
        lab = subprocess.Popen([sys.executable, "-m", "hil", "lab", "--transport",
                                args.transport, "--duration", str(args.duration), "--no-live",
                                "--out", str(out)], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        samples: dict[str, list[tuple[float, int]]] = {}
        t0 = time.monotonic()
        while lab.poll() is None:
            now = time.monotonic() - t0
            for name, pid in children(lab.pid).items():
                kib = rss_kib(pid)
                if kib is not None:
                    samples.setdefault(name, []).append((now, kib))
            time.sleep(10.0)
        tables = read_tables(out / "plant.mcap", ["/plant/state", "/plant/timing"])
        state, timing = tables["/plant/state"], tables["/plant/timing"]
        print(f"lab exit code {lab.returncode}; {args.duration:g} s over {args.transport}")
        for name, series in samples.items():
            if len(series) < 8:
                print(f"{name}: too few samples ({len(series)})")
                continue
            t = np.array([s[0] for s in series])
            m = np.array([s[1] for s in series], dtype=float)
            warm = m[t >= 60][0] if (t >= 60).any() else m[0]
            print(f"{name:>19}: RSS {warm / 1024:.1f} MiB after the first minute -> "
                  f"{m[-1] / 1024:.1f} MiB at the end: growth {m[-1] / warm - 1:+.1%} "
                  f"(target <= +5 %)")
        stamps = state["stamp_ns"].astype(np.int64)
        seq = state["seq"]
        span = (stamps[-1] - stamps[0]) / 1e9
        first = np.sum(stamps < stamps[0] + 60e9) / 60.0
        last = np.sum(stamps > stamps[-1] - 60e9) / 60.0
        gaps = int(np.sum(np.diff(seq) != 1))
        print(f"/plant/state: {len(seq)} samples over {span:.0f} s, seq gaps {gaps}; "
              f"ticks run per s: first minute {first:.1f}, last minute {last:.1f} (2000 "
              f"scheduled; the rest were skipped after an overrun, and counted)")
        for name in NODES.values():  # every file finished (summary, footer), nothing dropped
            info = recording_info(out / f"{name}.mcap")
            stats = read_tables(out / f"{name}.mcap", "/recorder/stats")["/recorder/stats"]
            print(f"{name:>10}.mcap: finished, {sum(info.message_counts.values())} messages, "
                  f"recorder dropped {int(stats['dropped'][-1])}")
        late = timing["lateness_ns"].astype(float) / 1e3
        over = timing["overrun"].astype(bool)
        minute = ((timing["stamp_ns"] - timing["stamp_ns"][0]) // 60_000_000_000).astype(int)
        per_min = [over[minute == m].mean() for m in range(minute.max() + 1)]
        print(f"timing: overruns {int(over.sum())}/{len(over)} = {over.mean():.4%}; lateness p99 "
              f"{np.percentile(late, 99):.1f} p99.9 {np.percentile(late, 99.9):.1f} µs; "
              f"overruns per minute {', '.join(f'{x:.3%}' for x in per_min)}")
        # Drift: each executed tick's deadline (its stamp minus its lateness) against its slot
        # number on the 0.5 ms grid; a loop that drifted would leave the grid.
        deadline = timing["stamp_ns"].astype(np.int64) - timing["lateness_ns"].astype(np.int64)
        rel = deadline - deadline[0]
        slot = np.round(rel / 500_000).astype(np.int64)
        rate = 1e9 / np.polyfit(slot, rel, 1)[0]
        off_grid = np.abs(rel - slot * 500_000)
        print(f"schedule: {rate:.4f} ticks/s fitted over {slot[-1]} slots; deadlines off the "
              f"0.5 ms grid by p99 {np.percentile(off_grid, 99) / 1e3:.1f} us (wall vs "
              f"monotonic clock steps), max {off_grid.max() / 1e3:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
