"""`hil replay` on a long session: `hil.analysis.replay.analyse` end to end against the official
reader.

A synthetic 10-minute session at 2 kHz is written once, with the Recorder, into a temporary
directory: /plant/state and /plant/timing every 0.5 ms tick (1.2 million messages each), and
/controller/command, /controller/reference and /link/rtt at 100 Hz, plus the recorder's own
/recorder/stats. Then, side by side in one run (the machine is shared and noisy: compare the
ratio), median of `--repeat`:

- baseline: the official reader's plain iteration over the same file,
  `mcap.reader.make_reader(f).iter_messages()`, without JSON decoding;
- `analyse(path, workers=W)`: reading every topic into columns, JSON decoding, merging,
  tracking metrics per step, the RTT statistics and shifted-gamma fit, timing, events,
  recorder counters; W reader processes (1: all in this process).

Target: analyse <= 20 s for the 10-minute session.

Run: .venv/bin/python bench/bench_replay.py [--minutes 10] [--repeat 3] [--workers 1,2]
[--session FILE]   (--session: reuse a file written before, skips the ~75 s of writing)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from scipy.signal import lfilter

from hil.analysis import analyse
from hil.core.clock import FakeClock
from hil.recording.recorder import Recorder

T0 = 1_800_000_000_000_000_000
TICK_NS = 500_000
RATIO = 20  # ticks per 10 ms controller period


def write_session(path: Path, minutes: float, seed: int = 0) -> int:
    """Write the synthetic session; returns the number of messages written."""
    rng = np.random.default_rng(seed)
    n_ticks = int(minutes * 60 / (TICK_NS * 1e-9))
    n_ctrl = n_ticks // RATIO
    t = np.arange(n_ctrl) * 0.01
    reference = np.where(np.mod(t - 0.5, 6.0) < 3.0, 0.15, 0.05)
    reference[t < 0.5] = 0.05
    ref_ticks = np.repeat(reference, RATIO)
    a = TICK_NS * 1e-9 / 0.3  # a first-order response, 0.3 s time constant
    position = lfilter([a], [1.0, a - 1.0], ref_ticks - 0.05) + 0.05
    lateness = rng.gamma(2.0, 15e3, n_ticks).astype(np.int64)
    compute = rng.normal(40e3, 5e3, n_ticks).astype(np.int64)
    rtt = 0.01 + rng.gamma(1.73, 0.0116, n_ctrl)
    clock = FakeClock(0, wall_offset_ns=T0)
    written = 0
    with Recorder(path, node="bench", clock=clock, queue_size=250_000) as rec:
        rec.add_metadata("session", {"plant": {"tick_s": 5e-4}, "session": {"seed": seed}})
        rec.add_metadata("design", {"kp": 12.75, "ki": 31.18, "kd": 0.147, "omega0": 43.3,
                                    "b": 0.0, "tau_sp": 0.54})
        overruns = 0
        for i in range(n_ticks):
            stamp = T0 + i * TICK_NS
            clock.sleep_until_ns(i * TICK_NS)
            c = i // RATIO
            ok = rec.write("/plant/state", {
                "seq": i + 1, "stamp_ns": stamp, "position_m": float(position[i]),
                "velocity_m_s": 0.0, "load_pressure_pa": 1.0e6, "spool": 0.1,
                "valve_applied": 0.1, "status": 0, "applied_seq": c}, publish_time_ns=stamp,
                sequence=i + 1)
            late = int(lateness[i])
            overruns += late > TICK_NS
            ok &= rec.write("/plant/timing", {
                "seq": i + 1, "stamp_ns": stamp, "lateness_ns": late,
                "compute_ns": int(compute[i]), "overrun": late > TICK_NS,
                "overruns_total": overruns}, publish_time_ns=stamp, sequence=i + 1)
            written += 2
            if i % RATIO == 0:
                r = float(reference[c])
                ok &= rec.write("/controller/command", {
                    "seq": c + 1, "stamp_ns": stamp, "echo_seq": i, "echo_stamp_ns": stamp,
                    "echo_arrival_ns": stamp,
                    "u": 0.1, "v": 0.1, "p_term": 0.05, "i_term": 0.05, "d_term": 0.0,
                    "reference_m": r, "measured_m": float(position[i]), "saturated": False},
                    publish_time_ns=stamp, sequence=c + 1)
                ok &= rec.write("/controller/reference", {
                    "seq": c + 1, "stamp_ns": stamp, "reference_m": r,
                    "filtered_reference_m": r}, publish_time_ns=stamp, sequence=c + 1)
                ok &= rec.write("/link/rtt", {
                    "seq": i + 1, "stamp_ns": stamp, "rtt_s": float(rtt[c]),
                    "command_seq": c + 1}, publish_time_ns=stamp, sequence=c + 1)
                written += 3
            if not ok:
                raise SystemExit("the recorder dropped messages: the bench needs them all")
            if i % 50_000 == 0:
                rec.flush(timeout_s=None)  # keep the queue short: nothing may be dropped
    return written


def plain_iteration(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        for _ in make_reader(f).iter_messages():
            n += 1
    return n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="session length")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of each (median)")
    parser.add_argument("--workers", default="1,2",
                        help="reader processes of analyse() to time, comma-separated")
    parser.add_argument("--session", help="reuse this session file instead of writing one")
    args = parser.parse_args()
    workers = [int(w) for w in args.workers.split(",") if w.strip()]
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        if args.session:
            path = Path(args.session)
        else:
            path = Path(tmp) / "session.mcap"
            t = time.perf_counter()
            n = write_session(path, args.minutes)
            print(f"wrote {n} messages ({args.minutes:g} min at 2 kHz), "
                  f"{path.stat().st_size / 1e6:.1f} MB, in {time.perf_counter() - t:.1f} s")
        base: list[float] = []
        ours: dict[int, list[float]] = {w: [] for w in workers}
        for _ in range(args.repeat):
            t = time.perf_counter()
            count = plain_iteration(path)
            base.append(time.perf_counter() - t)
            for w in workers:
                t = time.perf_counter()
                report = analyse(path, workers=w)
                ours[w].append(time.perf_counter() - t)
        assert sum(report.topics.values()) == count, (report.topics, count)
        assert report.timing is not None
        assert report.timing["ticks"] == report.topics["/plant/timing"]
        b = statistics.median(base)
        limit = 20.0 * count / 2_580_000
        print(f"{count} messages; runs interleaved; medians of {args.repeat}")
        print(f"baseline: official reader, plain iter_messages (no JSON): {b:6.2f} s "
              f"({b / count * 1e6:.2f} µs/message)  runs {_runs(base)}")
        for w, times in ours.items():
            o = statistics.median(times)
            print(f"analyse(workers={w}): read, decode, analyse:         {o:6.2f} s "
                  f"({o / count * 1e6:.2f} µs/message)  runs {_runs(times)}  "
                  f"ratio to baseline {o / b:.2f}  target <= {limit:.1f} s "
                  f"{'met' if o <= limit else 'NOT met'}")
        tr = report.tracking or {}
        fit = (report.rtt or {}).get("fit") or {}
        print(f"(sanity: {tr.get('steps')} steps, IAE {tr.get('iae')} m·s, RTT fit shape "
              f"{fit.get('shape')} vs 1.73)")
    return 0


def _runs(times: list[float]) -> str:
    return ", ".join(f"{x:.2f}" for x in times)


if __name__ == "__main__":
    sys.exit(main())
