"""The clocks of a session recorded on several hosts: each node stamps with its own wall clock
(docs/recording.md), so `hil replay` estimates every file's offset from the frames themselves
and moves the controller's and netem's stamps onto the plant's clock before it computes
anything (docs/replay.md, "Clocks").

The estimate is NTP's. For a STATE the plant stamped t1 (plant clock), the controller took in
at t2 and answered with a COMMAND stamped t3 (controller clock), which the plant read at t4
(its /link/rtt record), the controller's clock is ahead of the plant's by

    offset = ((t2 - t1) + (t3 - t4)) / 2,    round trip  delta = (t4 - t1) - (t3 - t2),

exactly when both directions took as long; whatever the asymmetry, the true offset lies within
delta / 2 of it. The pairs with the smallest round trip (the lowest `FRACTION`) give the
estimate (their median offset) and its uncertainty (half the largest round trip among them).
Where netem's recording is there too, the same estimate runs hop by hop on netem's arrival
and release stamps (plant to netem, netem to controller): those hops carry no injected delay,
so a delay model that is not the same both ways (netem's default `rtt` split puts the whole
round trip on the commands) biases nothing, and the bound is the wire's. Of the estimates the
one with the smaller uncertainty is used; it is applied only when it is distinguishable from
zero (|offset| > uncertainty), so a one-host session is left exactly as recorded.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.analysis.load import RecordedSession
from hil.recording.read import TopicTable

#: The share of pairs, by smallest round trip, that the estimate uses (at least `MIN_PAIRS`).
FRACTION = 0.05
MIN_PAIRS = 5

#: Which topics each node writes, and their fields that are instants on the writer's clock
#: (echo_stamp_ns is the plant's stamp echoed, and stays; netem's anchor_ns is shifted where it
#: is the arrival, its own stamp, and kept where it is the echoed sample's, the plant's).
NODE_TOPICS = {"controller": {"/controller/command": ("stamp_ns", "echo_arrival_ns"),
                              "/controller/reference": ("stamp_ns",)},
               "netem": {"/netem/delay": ("stamp_ns", "arrival_ns", "release_ns",
                                          "scheduled_ns")}}


def ntp_estimate(t1: np.ndarray, t2: np.ndarray, t3: np.ndarray, t4: np.ndarray, *,
                 fraction: float = FRACTION) -> dict[str, Any] | None:
    """The offset of the clock of t2, t3 from that of t1, t4 (s, positive: ahead), from the
    pairs with the smallest round trip. None without `MIN_PAIRS` pairs."""
    t1, t2, t3, t4 = (np.asarray(t, dtype=np.int64) for t in (t1, t2, t3, t4))
    n = len(t1)
    if n < MIN_PAIRS:
        return None
    theta = ((t2 - t1) + (t3 - t4)).astype(float) / 2e9
    delta = ((t4 - t1) - (t3 - t2)).astype(float) / 1e9
    k = min(n, max(MIN_PAIRS, math.ceil(fraction * n)))
    best = np.argsort(delta, kind="stable")[:k]
    return {"offset_s": float(np.median(theta[best])),
            "uncertainty_s": float(delta[best].max() / 2),
            "spread_s": float(theta[best].std()), "pairs": int(k), "of": int(n),
            "round_trip_min_s": float(delta[best].min())}


def hop_estimate(up: np.ndarray, down: np.ndarray, *,
                 fraction: float = FRACTION) -> dict[str, Any] | None:
    """The same from two independent one-way streams: `up` = receive (other clock) minus send
    (reference clock), `down` = receive (reference) minus send (other), in ns: the lowest
    `fraction` of each is the least delayed."""
    up, down = np.asarray(up, dtype=np.int64), np.asarray(down, dtype=np.int64)
    if len(up) < MIN_PAIRS or len(down) < MIN_PAIRS:
        return None

    def low(x: np.ndarray) -> tuple[float, int]:
        k = min(len(x), max(MIN_PAIRS, math.ceil(fraction * len(x))))
        return float(np.median(np.sort(x)[:k])) / 1e9, k

    (u, ku), (d, kd) = low(up), low(down)
    return {"offset_s": (u - d) / 2, "uncertainty_s": (u + d) / 2, "pairs": min(ku, kd),
            "of": int(min(len(up), len(down)))}


def _index(keys: np.ndarray) -> dict[int, int]:
    return {int(k): i for i, k in enumerate(keys)}


def _end_to_end(s: RecordedSession) -> tuple[dict[str, Any] | None, dict[str, np.ndarray]]:
    """The controller against the plant from /controller/command and /link/rtt; also the
    pairs' stamps (for the one-way delays)."""
    cmd, rtt = s.table("/controller/command"), s.table("/link/rtt")
    if cmd is None or rtt is None or "echo_arrival_ns" not in cmd.columns \
            or "command_seq" not in rtt.columns:
        return None, {}
    by_seq = _index(cmd["seq"])
    rows = [(i, by_seq[int(c)]) for i, c in enumerate(rtt["command_seq"]) if int(c) in by_seq]
    rows = [(i, j) for i, j in rows if int(rtt["seq"][i]) == int(cmd["echo_seq"][j])]
    if not rows:
        return None, {}
    ri, ci = (np.array(x, dtype=np.int64) for x in zip(*rows, strict=True))
    pairs = {"t1": np.asarray(cmd["echo_stamp_ns"], dtype=np.int64)[ci],
             "t2": np.asarray(cmd["echo_arrival_ns"], dtype=np.int64)[ci],
             "t3": np.asarray(cmd["stamp_ns"], dtype=np.int64)[ci],
             "t4": np.asarray(rtt["stamp_ns"], dtype=np.int64)[ri],
             "echo_seq": np.asarray(cmd["echo_seq"], dtype=np.int64)[ci],
             "command_seq": np.asarray(cmd["seq"], dtype=np.int64)[ci]}
    keep = pairs["t2"] > 0  # a command of a controller that did not record its arrivals
    pairs = {k: v[keep] for k, v in pairs.items()}
    est = ntp_estimate(pairs["t1"], pairs["t2"], pairs["t3"], pairs["t4"])
    return est, pairs


def _netem_rows(s: RecordedSession, direction: str) -> dict[str, np.ndarray] | None:
    net = s.table("/netem/delay")
    if net is None or "arrival_ns" not in net.columns:
        return None
    sel = (net["direction"] == direction) & ~np.asarray(net["dropped"], dtype=bool)
    return {name: np.asarray(net[name])[sel] for name in ("frame_seq", "arrival_ns",
                                                          "release_ns", "delay_s")}


def _via_netem(s: RecordedSession) -> dict[str, dict[str, Any] | None]:
    """netem against the plant, and the controller against netem (then against the plant)."""
    up, down = _netem_rows(s, "uplink"), _netem_rows(s, "downlink")
    state, rtt, cmd = s.table("/plant/state"), s.table("/link/rtt"), s.table("/controller/command")
    out: dict[str, dict[str, Any] | None] = {"netem": None, "controller": None}
    if up is None or down is None:
        return out
    up_by_seq, down_by_seq = _index(up["frame_seq"]), _index(down["frame_seq"])

    def join(keys: np.ndarray, index: dict[int, int]) -> tuple[np.ndarray, np.ndarray]:
        found = [(i, index[int(k)]) for i, k in enumerate(keys) if int(k) in index]
        if not found:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        a, b = zip(*found, strict=True)
        return np.array(a, dtype=np.int64), np.array(b, dtype=np.int64)

    netem = None
    if state is not None and rtt is not None and "command_seq" in rtt.columns:
        si, ui = join(state["seq"], up_by_seq)  # plant sends a STATE, netem takes it in
        ri, di = join(rtt["command_seq"], down_by_seq)  # netem releases a COMMAND, plant reads
        netem = hop_estimate(up["arrival_ns"][ui] - np.asarray(state["stamp_ns"])[si],
                             np.asarray(rtt["stamp_ns"])[ri] - down["release_ns"][di])
    out["netem"] = netem
    if netem is not None and cmd is not None and "echo_arrival_ns" in cmd.columns:
        ci, ui = join(cmd["echo_seq"], up_by_seq)  # netem releases a STATE, controller takes it
        cj, dj = join(cmd["seq"], down_by_seq)  # the controller sends a COMMAND, netem takes it
        t2 = np.asarray(cmd["echo_arrival_ns"])[ci]
        keep = t2 > 0
        hop = hop_estimate(t2[keep] - up["release_ns"][ui][keep],
                           down["arrival_ns"][dj] - np.asarray(cmd["stamp_ns"])[cj])
        if hop is not None:
            out["controller"] = {
                "offset_s": hop["offset_s"] + netem["offset_s"],
                "uncertainty_s": hop["uncertainty_s"] + netem["uncertainty_s"],
                "pairs": hop["pairs"], "of": hop["of"],
                "to_netem": hop}
    return out


def _file_of(s: RecordedSession, node: str) -> str | None:
    """The file `node` recorded (its recorder's `software` metadata names it)."""
    for path, meta in s.file_metadata.items():
        if meta.get("software", {}).get("node") == node:
            return path
    return str(s.paths[0]) if len(s.paths) == 1 else None  # one file holds every node's


def _shift(table: TopicTable, fields: tuple[str, ...], offset_ns: int,
           rows: np.ndarray | None = None) -> TopicTable:
    """The table with `offset_ns` taken off its log and publish times and `fields` (in `rows`,
    default all), sorted by log time again."""
    sel = np.ones(len(table), dtype=bool) if rows is None else rows
    times = {}
    for name in ("log_time_ns", "publish_time_ns"):
        col = getattr(table, name).copy()
        col[sel] -= offset_ns
        times[name] = col
    columns = dict(table.columns)
    anchor = columns.get("anchor_ns")
    if anchor is not None and "arrival_ns" in columns:  # netem: where it is its own stamp
        anchor = np.asarray(anchor, dtype=np.int64).copy()
        own = sel & (anchor == np.asarray(columns["arrival_ns"], dtype=np.int64))
        anchor[own] -= offset_ns
        columns["anchor_ns"] = anchor
    for name in fields:
        if name in columns:
            col = np.asarray(columns[name], dtype=np.int64).copy()
            col[sel & (col != 0)] -= offset_ns  # 0: not recorded
            columns[name] = col
    order = np.argsort(times["log_time_ns"], kind="stable")
    return TopicTable(topic=table.topic, log_time_ns=times["log_time_ns"][order],
                      publish_time_ns=times["publish_time_ns"][order],
                      sequence=table.sequence[order],
                      columns={k: v[order] for k, v in columns.items()})


def apply_offset(s: RecordedSession, node: str, offset_s: float) -> None:
    """Move every stamp `node` recorded (its topics, its /events) onto the plant's clock."""
    offset_ns = int(round(offset_s * 1e9))
    for topic, fields in NODE_TOPICS[node].items():
        table = s.table(topic)
        if table is not None:
            s.tables[topic] = _shift(table, fields, offset_ns)
    events = s.table("/events")
    if events is not None and "source" in events.columns:
        mine = np.asarray(events["source"]).astype(str) == node
        if mine.any():
            s.tables["/events"] = _shift(events, ("stamp_ns",), offset_ns, mine)


def _delay_stats(x: np.ndarray) -> dict[str, Any]:
    x = x[np.isfinite(x)]
    if not x.size:
        return {"n": 0}
    p50, p99 = np.percentile(x, [50, 99])
    return {"n": int(x.size), "min_s": float(x.min()), "p50_s": float(p50),
            "p99_s": float(p99), "max_s": float(x.max())}


def one_way_delays(s: RecordedSession, pairs: dict[str, np.ndarray],
                   offset_s: float) -> dict[str, Any] | None:
    """Uplink (STATE: plant stamp to the controller's take) and downlink (COMMAND: controller
    stamp to the plant's read) delays on the plant's clock; with /netem/delay, each frame's
    excess over the delay netem injected into it (the wire, and the wait for the receiver's
    next tick or period)."""
    if not pairs:
        return None
    off = int(round(offset_s * 1e9))
    up = ((pairs["t2"] - off) - pairs["t1"]) / 1e9
    down = (pairs["t4"] - (pairs["t3"] - off)) / 1e9
    out: dict[str, Any] = {"uplink": _delay_stats(up), "downlink": _delay_stats(down)}
    for name, delays, keys in (("uplink", up, pairs["echo_seq"]),
                               ("downlink", down, pairs["command_seq"])):
        rows = _netem_rows(s, name)
        if rows is None:
            continue
        injected = dict(zip(rows["frame_seq"].tolist(), rows["delay_s"].tolist(),
                            strict=True))
        d = np.array([injected.get(int(k), np.nan) for k in keys], dtype=float)
        out[name]["excess_over_netem"] = _delay_stats(delays - d)
    return out


def clocks_section(s: RecordedSession, warnings: list[str], *,
                   apply: bool = True) -> dict[str, Any]:
    """Estimate the controller's and netem's clock offsets from the plant's, apply them to `s`
    (when distinguishable from zero, and `apply`) and say what was done."""
    reference = _file_of(s, "plant")
    end_to_end, pairs = _end_to_end(s)
    via = _via_netem(s)
    nodes: dict[str, Any] = {}
    for node, candidates in (("netem", {"via_netem": via["netem"]}),
                             ("controller", {"end_to_end": end_to_end,
                                             "via_netem": via["controller"]})):
        usable = {k: v for k, v in candidates.items() if v is not None}
        topic = next(iter(NODE_TOPICS[node]))
        if not usable:
            if s.table(topic) is not None:
                warnings.append(f"no clock offset estimate for {node} (its frames cannot be "
                                "paired with the plant's): its stamps are taken as they are")
            continue
        method = min(usable, key=lambda k: usable[k]["uncertainty_s"])
        chosen = usable[method]
        applied = apply and abs(chosen["offset_s"]) > chosen["uncertainty_s"] + 1e-9
        nodes[node] = {"file": _file_of(s, node), "offset_s": chosen["offset_s"],
                       "uncertainty_s": chosen["uncertainty_s"], "pairs": chosen["pairs"],
                       "method": method, "applied": applied, "estimates": usable}
        if applied:
            apply_offset(s, node, chosen["offset_s"])
    ctrl = nodes.get("controller")
    out: dict[str, Any] = {
        "reference": reference, "reference_node": "plant",
        "offset_s": ctrl["offset_s"] if ctrl else None,
        "uncertainty_s": ctrl["uncertainty_s"] if ctrl else None,
        "pairs": ctrl["pairs"] if ctrl else None,
        "nodes": nodes,
        "one_way": one_way_delays(s, pairs, ctrl["offset_s"] if ctrl and ctrl["applied"]
                                  else 0.0)}
    return out
