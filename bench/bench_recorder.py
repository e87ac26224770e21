"""Caller-side cost of `Recorder.write` and the writer thread's throughput.

Measured side by side in one run (the machine is shared and noisy, so compare ratios):

- baseline: a bare `deque.append` of the same tuple write() queues (with a `time.time_ns()`
  stamp, as write() takes one);
- `Recorder.write` with its writer thread running, in a tight loop (worst case: the writer is
  busy the whole time and competes for the GIL) and paced like the plant (4 messages per
  0.5 ms tick);
- a synchronous mcap write (JSON encode + `Writer.add_message`, zstd chunks, to a file), what
  the caller would pay without the recorder;
- throughput: messages per second the writer thread encodes, compresses and writes.

Run: .venv/bin/python bench/bench_recorder.py [--n 100000] [--paced-s 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections import deque
from pathlib import Path

from mcap.writer import CompressionType, Writer

from hil.recording import Recorder
from hil.recording.recorder import encode_message


def _message(i: int, stamp: int) -> dict:
    return {
        "seq": i,
        "stamp_ns": stamp,
        "position_m": 0.01234 + 1e-7 * i,
        "velocity_m_s": 0.001,
        "load_pressure_pa": 1.2e6,
        "spool": 0.1,
        "valve_command": 0.05,
        "status": 0,
        "command_seq": i // 20,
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


def bench_recorder_paced(duration_s: float, path: Path) -> tuple[list[int], int, int]:
    """4 writes per 0.5 ms tick (state, timing, rtt, events-ish), sleeping between ticks."""
    pc, now = time.perf_counter_ns, time.time_ns
    out = []
    tick_ns = 500_000
    topics = ("/plant/state", "/plant/timing", "/link/rtt", "/controller/command")
    with Recorder(path, node="bench") as rec:
        write = rec.write
        t_next = time.monotonic_ns()
        t_end = t_next + int(duration_s * 1e9)
        i = 0
        while t_next < t_end:
            stamp = now()
            m = _message(i, stamp)
            for topic in topics:
                t0 = pc()
                write(topic, m, publish_time_ns=stamp, sequence=i)
                out.append(pc() - t0)
            i += 1
            t_next += tick_ns
            delay = t_next - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
    return out, rec.stats.total_dropped, i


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="messages per tight-loop case")
    parser.add_argument("--paced-s", type=float, default=2.0, help="duration of the paced case")
    args = parser.parse_args()

    stamp0 = time.time_ns()
    msgs = [_message(i, stamp0 + 500_000 * i) for i in range(args.n)]
    overhead = _timer_overhead(20_000)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmpdir = Path(tmp)
        base = bench_deque(msgs)
        tight, tight_drops, throughput = bench_recorder_tight(msgs, tmpdir / "tight.mcap")
        paced, paced_drops, ticks = bench_recorder_paced(args.paced_s, tmpdir / "paced.mcap")
        sync, sync_rate = bench_sync_mcap(msgs, tmpdir / "sync.mcap")

    def row(name: str, samples: list[int]) -> dict:
        med, p99, mx = _percentiles([max(0, s - overhead) for s in samples])
        results[name] = {"n": len(samples), "median_us": med, "p99_us": p99, "max_us": mx}
        return results[name]

    b = row("deque.append (baseline)", base)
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
    print(f"paced: {ticks} ticks, {len(paced)} writes, {paced_drops} dropped")
    verdict = results["Recorder.write, tight loop"]["median_us"] <= 10.0
    print(f"median Recorder.write <= 10 µs: {'yes' if verdict else 'NO'}")
    print(json.dumps({"results": results, "throughput_msgs_s": throughput}, indent=None))


if __name__ == "__main__":
    main()
