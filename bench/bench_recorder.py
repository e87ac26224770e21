"""Caller-side cost of recording, the recorder process's throughput, what a crash loses.

Measured side by side in one run (the machine is shared and noisy, so compare ratios):

- baseline: a bare `deque.append` of the same tuple write() queues (with a `time.time_ns()`
  stamp, as write() takes one);
- the nodes' way: one slot written into the shared-memory ring (`TopicWriter.write` of
  `hil.recording.ring`) with the recorder process consuming, in a tight loop and paced like
  the plant; the recorder process's throughput (messages from the first write to a finished
  file); and the plant killed at a random moment: what is missing from the file its recorder
  process then finishes;
- the in-process `Recorder` (for non-real-time code):
- `Recorder.write` with its writer thread running, in a tight loop (worst case: the writer is
  busy the whole time and competes for the GIL) and paced like the plant (4 messages per
  0.5 ms tick);
- a synchronous mcap write (JSON encode + `Writer.add_message`, zstd chunks, to a file), what
  the caller would pay without the recorder;
- throughput: messages per second the writer thread encodes, compresses and writes;
- data at risk: a writer process at 2 kHz killed with SIGKILL at a random moment, then
  `recover`: how many seconds of ticks before the kill are missing (default flush 0.25 s).

Run: .venv/bin/python bench/bench_recorder.py [--n 100000] [--paced-s 2] [--kills 4]
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

from mcap.writer import CompressionType, Writer

from hil.recording import Recorder, recover
from hil.recording.recorder import encode_message


def _message(i: int, stamp: int) -> dict:
    return {
        "seq": i,
        "stamp_ns": stamp,
        "position_m": 0.01234 + 1e-7 * i,
        "velocity_m_s": 0.001,
        "load_pressure_pa": 1.2e6,
        "spool": 0.1,
        "valve_applied": 0.05,
        "status": 0,
        "applied_seq": i // 20,
    }


def _percentiles(samples_ns: list[int]) -> tuple[float, float, float]:
    s = sorted(samples_ns)
    return (
        statistics.median(s) / 1000,
        s[min(len(s) - 1, int(0.99 * len(s)))] / 1000,
        s[-1] / 1000,
    )


def _timer_overhead(n: int) -> int:
    pc = time.perf_counter_ns
    samples = []
    for _ in range(n):
        t0 = pc()
        samples.append(pc() - t0)
    return int(statistics.median(samples))


def bench_deque(msgs: list[dict]) -> list[int]:
    q: deque = deque()
    pc, now = time.perf_counter_ns, time.time_ns
    out = []
    for i, m in enumerate(msgs):
        t0 = pc()
        if len(q) < 1 << 30:
            q.append(("/plant/state", now(), m["stamp_ns"], i, m))
        out.append(pc() - t0)
    return out


def bench_recorder_tight(msgs: list[dict], path: Path) -> tuple[list[int], int, float]:
    pc = time.perf_counter_ns
    out = []
    with Recorder(path, node="bench", queue_size=len(msgs) + 10) as rec:
        write = rec.write
        t_start = time.perf_counter()
        for i, m in enumerate(msgs):
            t0 = pc()
            write("/plant/state", m, publish_time_ns=m["stamp_ns"], sequence=i)
            out.append(pc() - t0)
    elapsed = time.perf_counter() - t_start  # includes draining the backlog and finishing
    return out, rec.stats.total_dropped, len(msgs) / elapsed


def _values(m: dict) -> tuple:
    return tuple(m[k] for k in ("seq", "stamp_ns", "position_m", "velocity_m_s",
                                "load_pressure_pa", "spool", "valve_applied", "status",
                                "applied_seq"))


def bench_ring_tight(msgs: list[dict], path: Path) -> tuple[list[int], int, float]:
    """Ring writes as fast as they go; the recorder process's throughput to a finished file."""
    from hil.recording.messages import PLANT_STATE
    from hil.recording.process import RecorderProcess

    values = [_values(m) for m in msgs]
    rec = RecorderProcess(path, node="bench", messages=[PLANT_STATE],
                          capacities={"/plant/state": len(msgs) + 16}).start()
    write = rec.channel("/plant/state").write
    pc = time.perf_counter_ns
    out = []
    t_start = time.perf_counter()
    for v in values:
        t0 = pc()
        write(*v)
        out.append(pc() - t0)
    dropped = rec.dropped_total
    rec.close()  # waits for the recorder process to take everything and finish the file
    return out, dropped, len(msgs) / (time.perf_counter() - t_start)


def bench_ring_paced(duration_s: float, path: Path) -> tuple[list[int], list[int], int, int]:
    from hil.recording.messages import PLANT_STATE
    from hil.recording.process import RecorderProcess

    rec = RecorderProcess(path, node="bench", messages=[PLANT_STATE]).start()
    ch = rec.channel("/plant/state").write

    def write(topic, message, *, publish_time_ns, sequence):
        return ch(*_values(message))

    cost, late, ticks = _paced_loop(write, duration_s, topics=("/plant/state",) * 4)
    dropped = rec.dropped_total
    rec.close()
    return cost, late, ticks, dropped


# A 2 kHz plant-like writer through the ring that prints every tick count it has written.
_KILLED_RING_CHILD = r"""
import sys, time
sys.path.insert(0, sys.argv[2])
from bench_recorder import _message, _values
from hil.recording.messages import PLANT_STATE
from hil.recording.process import RecorderProcess
rec = RecorderProcess(sys.argv[1], node="bench", messages=[PLANT_STATE]).start()
write = rec.channel("/plant/state").write
seq, t_next = 0, time.monotonic()
while True:
    seq += 1
    write(*_values(_message(seq, time.time_ns())))
    if seq % 20 == 0:
        print(seq, flush=True)
    t_next += 0.0005
    delay = t_next - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""


def bench_kill_ring(trials: int, tmpdir: Path) -> list[int]:
    """Messages written before a SIGKILL of the writer that its finished file lacks."""
    from hil.recording.read import read_tables

    rng = random.Random(7)
    missing = []
    for k in range(trials):
        path = tmpdir / f"ring-killed{k}.mcap"
        proc = subprocess.Popen([sys.executable, "-c", _KILLED_RING_CHILD, str(path),
                                 str(Path(__file__).parent)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout is not None
        target = rng.randrange(2000, 6000)
        written = 0
        for line in proc.stdout:
            written = int(line)
            if written >= target:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the recorder process finishes the file itself
            try:
                state = read_tables(path, "/plant/state")["/plant/state"]
                break
            except Exception:
                time.sleep(0.1)
        missing.append(max(0, written - int(state["seq"].max())))
    return missing


def _paced_loop(write, duration_s: float,
                topics: tuple[str, ...] = ("/plant/state", "/plant/timing", "/link/rtt",
                                           "/controller/command"),
                ) -> tuple[list[int], list[int], int]:
    """4 writes per 0.5 ms tick, sleeping between ticks; per-write cost and tick lateness."""
    pc, now, mono = time.perf_counter_ns, time.time_ns, time.monotonic_ns
    cost, lateness = [], []
    tick_ns = 500_000
    t_next = mono()
    t_end = t_next + int(duration_s * 1e9)
    i = 0
    while t_next < t_end:
        lateness.append(mono() - t_next)
        stamp = now()
        m = _message(i, stamp)
        for topic in topics:
            t0 = pc()
            write(topic, m, publish_time_ns=stamp, sequence=i)
            cost.append(pc() - t0)
        i += 1
        t_next += tick_ns
        delay = t_next - mono()
        if delay > 0:
            time.sleep(delay * 1e-9)
    return cost, lateness, i


def bench_paced(duration_s: float, path: Path) -> dict[str, tuple[list[int], list[int], int]]:
    """The paced loop with a bare deque, then with the recorder (its thread running)."""
    q: deque = deque()

    def bare(topic, message, *, publish_time_ns, sequence):
        q.append((topic, time.time_ns(), publish_time_ns, sequence, message))
        return True

    out = {"deque": _paced_loop(bare, duration_s)}
    with Recorder(path, node="bench") as rec:
        out["recorder"] = _paced_loop(rec.write, duration_s)
    out["dropped"] = rec.stats.total_dropped
    return out


def bench_sync_mcap(msgs: list[dict], path: Path) -> tuple[list[int], float]:
    pc, now = time.perf_counter_ns, time.time_ns
    out = []
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start()
        sid = writer.register_schema("s", "jsonschema", b"{}")
        cid = writer.register_channel("/plant/state", "json", sid)
        t_start = time.perf_counter()
        last_flush = time.monotonic()
        for i, m in enumerate(msgs):
            t0 = pc()
            writer.add_message(cid, now(), encode_message(m), m["stamp_ns"], i)
            # The same periodic flush the recorder does, paid by the caller here.
            if time.monotonic() - last_flush >= 0.25:
                writer.flush()
                last_flush = time.monotonic()
            out.append(pc() - t0)
        writer.finish()
        elapsed = time.perf_counter() - t_start
    return out, len(msgs) / elapsed


# A 2 kHz writer (one /plant/state per tick) that prints every tick count it has written.
_KILLED_CHILD = r"""
import sys, time
from hil.recording import Recorder
from hil.recording.topics import example_message
rec = Recorder(sys.argv[1], node="bench").start()
seq, t_next = 0, time.monotonic()
while True:
    stamp = time.time_ns()
    rec.write("/plant/state", example_message("/plant/state", seq, stamp),
              publish_time_ns=stamp, sequence=seq)
    seq += 1
    if seq % 20 == 0:
        print(seq, flush=True)
    t_next += 0.0005
    delay = t_next - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""


def bench_kill(trials: int, tmpdir: Path) -> list[float]:
    """Seconds of 2 kHz ticks lost by a SIGKILL at a random moment (after 1 to 3 s)."""
    rng = random.Random(7)
    lost = []
    for k in range(trials):
        path = tmpdir / f"killed{k}.mcap"
        proc = subprocess.Popen(
            [sys.executable, "-c", _KILLED_CHILD, str(path)], stdout=subprocess.PIPE, text=True
        )
        assert proc.stdout is not None
        target = rng.randrange(2000, 6000)
        written = 0
        for line in proc.stdout:
            written = int(line)
            if written >= target:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        report = recover(path, tmpdir / f"fixed{k}.mcap")
        lost.append((written - report.messages.get("/plant/state", 0)) * 0.0005)
    return lost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="messages per tight-loop case")
    parser.add_argument("--paced-s", type=float, default=2.0, help="duration of the paced case")
    parser.add_argument("--kills", type=int, default=4, help="SIGKILL trials (0: skip)")
    args = parser.parse_args()

    stamp0 = time.time_ns()
    msgs = [_message(i, stamp0 + 500_000 * i) for i in range(args.n)]
    overhead = _timer_overhead(20_000)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        base = bench_deque(msgs)
        ring, ring_drops, ring_rate = bench_ring_tight(msgs, tmpdir / "ring.mcap")
        ring_paced, _, ring_ticks, ring_paced_drops = bench_ring_paced(args.paced_s,
                                                                       tmpdir / "ringp.mcap")
        ring_missing = bench_kill_ring(args.kills, tmpdir) if args.kills > 0 else []
        tight, tight_drops, throughput = bench_recorder_tight(msgs, tmpdir / "tight.mcap")
        paced_runs = bench_paced(args.paced_s, tmpdir / "paced.mcap")
        paced, lateness_rec, ticks = paced_runs["recorder"]
        _, lateness_bare, _ = paced_runs["deque"]
        paced_drops = paced_runs["dropped"]
        sync, sync_rate = bench_sync_mcap(msgs, tmpdir / "sync.mcap")
        lost = bench_kill(args.kills, tmpdir) if args.kills > 0 else []

    def row(name: str, samples: list[int]) -> dict:
        med, p99, mx = _percentiles([max(0, s - overhead) for s in samples])
        results[name] = {"n": len(samples), "median_us": med, "p99_us": p99, "max_us": mx}
        return results[name]

    b = row("deque.append (baseline)", base)
    row("ring slot write, tight loop", ring)
    row("ring slot write, paced 2 kHz x 4", ring_paced)
    row("Recorder.write, tight loop", tight)
    row("Recorder.write, paced 2 kHz x 4", paced)
    row("sync mcap write (json + add_message)", sync)
    print(f"timer overhead subtracted: {overhead} ns per sample")
    print(f"{'case':40s} {'n':>8s} {'median µs':>10s} {'p99 µs':>9s} {'max µs':>9s} {'x base':>7s}")
    for name, r in results.items():
        ratio = r["median_us"] / b["median_us"] if b["median_us"] > 0 else float("nan")
        print(
            f"{name:40s} {r['n']:8d} {r['median_us']:10.2f} {r['p99_us']:9.2f} "
            f"{r['max_us']:9.1f} {ratio:7.1f}"
        )
    print(
        f"tight loop: {tight_drops} dropped; writer throughput {throughput:,.0f} messages/s "
        f"(write + drain + finish); synchronous mcap {sync_rate:,.0f} messages/s"
    )
    print(f"ring: {ring_drops} dropped in the tight loop; recorder process {ring_rate:,.0f} "
          f"messages/s from the first write to the finished file; paced {ring_ticks} ticks, "
          f"{ring_paced_drops} dropped")
    if ring_missing:
        print(f"writer SIGKILLed at 2 kHz, its recorder process finished the file: messages "
              f"written but missing: {ring_missing}")
    print(f"paced: {ticks} ticks, {len(paced)} writes, {paced_drops} dropped")
    for name, late in (("deque only", lateness_bare), ("recorder", lateness_rec)):
        med, p99, mx = _percentiles(late)
        print(
            f"  tick lateness with {name:10s}: median {med:.0f} µs, p99 {p99:.0f} µs, "
            f"max {mx:.0f} µs"
        )
    if lost:
        print(
            f"SIGKILL at 2 kHz, flush every 0.25 s: lost {', '.join(f'{x:.3f}' for x in lost)} s "
            f"of ticks (max {max(lost):.3f} s; the limit is 0.5 s)"
        )
    verdict = results["ring slot write, paced 2 kHz x 4"]["median_us"] <= 10.0
    print(f"median ring slot write <= 10 µs: {'yes' if verdict else 'NO'}")
    summary = {"results": results, "throughput_msgs_s": throughput, "sigkill_lost_s": lost,
               "ring_msgs_s": ring_rate, "ring_sigkill_missing": ring_missing}
    print(json.dumps(summary, indent=None))


if __name__ == "__main__":
    main()
