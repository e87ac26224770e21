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

from hil.clock import FakeClock
from hil.recording.recorder import Recorder
from hil.sim import SimResult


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

    def states() -> Any:
        for i in range(n_ticks):
            stamp = ns(result.t[i])
            yield stamp, "/plant/state", {
                "seq": i + 1, "stamp_ns": stamp, "position_m": float(x[i]),
                "velocity_m_s": None, "load_pressure_pa": None, "spool": None,
                "valve_command": float(u_applied[i]), "status": 0, "command_seq": -1}, i + 1

    def commands() -> Any:
        for c in range(n_cmd):
            stamp = ns(result.command_t[c])
            j = int(echo[c])
            measured = float(x[j]) if j >= 0 else float(x[0])
            yield stamp, "/controller/command", {
                "seq": c + 1, "stamp_ns": stamp, "echo_seq": j + 1 if j >= 0 else 0,
                "echo_stamp_ns": ns(result.t[j]) if j >= 0 else 0,
                "u": float(result.command_u[0, c]), "v": float(result.command_v[0, c]),
                "p_term": float(terms["p_term"][c]), "i_term": float(terms["i_term"][c]),
                "d_term": float(terms["d_term"][c]),
                "reference_m": float(result.command_reference[c]), "measured_m": measured,
                "saturated": bool(terms["saturated"][c])}, c + 1
            yield stamp, "/controller/reference", {
                "seq": c + 1, "stamp_ns": stamp,
                "reference_m": float(result.command_reference[c]),
                "filtered_reference_m": float(terms["reference_filtered"][c])}, c + 1

    def rtts() -> Any:
        order = np.argsort(arrival, kind="stable")
        for c in order:
            if np.isfinite(rtt[c]):
                stamp = ns(arrival[c] * dt)
                yield stamp, "/link/rtt", {"seq": int(echo[c]) + 1, "stamp_ns": stamp,
                                           "rtt_s": float(rtt[c]), "command_seq": int(c) + 1}, \
                    int(c) + 1

    def delays() -> Any:
        k = 0
        up, down = result.uplink_delay_s[0], result.downlink_delay_s[0]
        sends = [(result.t[i], "uplink", i + 1, up[i]) for i in range(n_ticks)]
        sends += [(result.command_t[c], "downlink", c + 1, down[c]) for c in range(n_cmd)]
        for t_send, direction, frame_seq, d in sorted(sends):
            k += 1
            stamp = ns(t_send)
            yield stamp, "/netem/delay", {
                "seq": k, "stamp_ns": stamp, "direction": direction, "frame_seq": frame_seq,
                "arrival_ns": stamp, "release_ns": ns(t_send + d), "delay_s": float(d),
                "dropped": False}, k

    total = n_ticks * 2 + n_cmd * 4
    clock = FakeClock(0, wall_offset_ns=0)
    clock.sleep_until_ns(t0)
    path = Path(path)
    # The queue holds the whole session: offline, nothing may be dropped for want of time.
    with Recorder(path, node="sim", clock=clock, queue_size=total + 1024) as rec:
        for name, data in (metadata or {}).items():
            rec.add_metadata(name, data)
        for stamp, topic, message, seq in heapq.merge(states(), commands(), rtts(), delays(),
                                                      key=lambda m: m[0]):
            clock.sleep_until_ns(stamp)
            rec.write(topic, message, publish_time_ns=stamp, sequence=seq)
    return path
