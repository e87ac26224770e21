"""`hil sim --record FILE`: the simulated session written as the real nodes write it.

One MCAP file with the topics of plant_node, controller_node and netem (docs/recording.md), on
simulated time: `log_time` is when the message would have been recorded (the plant tick, the
controller period, the arrival), starting at the wall-clock time the simulation ran. The first
run of a Monte Carlo is recorded. /plant/timing is left out: a simulation has no tick lateness.
"""

from __future__ import annotations

import heapq
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.clock import FakeClock
from hil.recording.recorder import Recorder
from hil.sim.engine import SimResult


def record_sim(result: SimResult, path: str | Path, *,
               metadata: dict[str, dict[str, Any]] | None = None) -> Path:
    """Write run 0 of `result` to `path`; returns the path."""
    s = result.settings
    dt = s.tick_s
    t0 = time.time_ns()

    def ns(t: float) -> int:
        return t0 + int(round(t * 1e9))

    x, u_applied = result.position[0], result.applied_u[0]
    echo, arrival, rtt = result.echo[0], result.arrival_tick[0], result.rtt_s[0]
    n_ticks, n_cmd = len(result.t), len(result.command_t)
    terms = {k: v[0] for k, v in result.terms.items()}

    # The command the valve applies at each tick: the newest that has arrived (older ones that
    # arrive late are rejected, as plant_node does).
    applied = np.zeros(n_ticks, dtype=np.int64)
    for c in range(n_cmd):
        if np.isfinite(rtt[c]) and 0 <= arrival[c] < n_ticks:
            applied[int(arrival[c])] = max(applied[int(arrival[c])], c + 1)
    applied = np.maximum.accumulate(applied)

    def states() -> Any:
        for i in range(n_ticks):
            stamp = ns(result.t[i])
            yield stamp, "/plant/state", (i + 1, stamp, float(x[i]), None, None, None,
                                          float(u_applied[i]), 0, int(applied[i]))

    def commands() -> Any:
        for c in range(n_cmd):
            stamp = ns(result.command_t[c])
            j = int(echo[c])
            measured = float(x[j]) if j >= 0 else float(x[0])
            yield stamp, "/controller/command", (
                c + 1, stamp, j + 1 if j >= 0 else 0, ns(result.t[j]) if j >= 0 else 0,
                stamp,  # the simulated controller takes its sample when it runs
                float(result.command_u[0, c]), float(result.command_v[0, c]),
                float(terms["p_term"][c]), float(terms["i_term"][c]), float(terms["d_term"][c]),
                float(result.command_reference[c]), measured, bool(terms["saturated"][c]))
            yield stamp, "/controller/reference", (
                c + 1, stamp, float(result.command_reference[c]),
                float(terms["reference_filtered"][c]))

    def rtts() -> Any:
        order = np.argsort(arrival, kind="stable")
        for c in order:
            if np.isfinite(rtt[c]):
                stamp = ns(arrival[c] * dt)
                yield stamp, "/link/rtt", (int(echo[c]) + 1, stamp, float(rtt[c]), int(c) + 1)

    def delays() -> Any:
        k = 0
        up, down = result.uplink_delay_s[0], result.downlink_delay_s[0]
        sends = [(result.t[i], "uplink", i + 1, up[i]) for i in range(n_ticks)]
        sends += [(result.command_t[c], "downlink", c + 1, down[c]) for c in range(n_cmd)]
        for t_send, direction, frame_seq, d in sorted(sends):
            k += 1
            stamp = ns(t_send)
            release = ns(t_send + d)
            yield stamp, "/netem/delay", (k, stamp, direction, frame_seq, stamp, release,
                                          float(d), False, "", release, float(d), stamp)

    total = n_ticks * 2 + n_cmd * 4
    clock = FakeClock(0, wall_offset_ns=0)
    clock.sleep_until_ns(t0)
    path = Path(path)
    # The queue holds the whole session: offline, nothing may be dropped for want of time.
    with Recorder(path, node="sim", clock=clock, queue_size=total + 1024) as rec:
        for name, data in (metadata or {}).items():
            rec.add_metadata(name, data)
        channels = {topic: rec.channel(topic) for topic in (
            "/plant/state", "/controller/command", "/controller/reference", "/link/rtt",
            "/netem/delay")}
        for stamp, topic, values in heapq.merge(states(), commands(), rtts(), delays(),
                                                key=lambda m: m[0]):
            clock.sleep_until_ns(stamp)
            channels[topic].write(*values)
    return path
