"""The sections of a replay report, each from its topics and partial when some are missing:
tracking, RTT, netem, timing, events and watchdog episodes, the recorders' own drops."""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.analysis.load import RecordedSession, decode_detail, reference_series
from hil.analysis.report import ReplayReport, summary_stats
from hil.core.errors import DesignError
from hil.protocol.status import STATUS_WATCHDOG
from hil.recording.read import TopicTable
from hil.sim.metrics import tracking_metrics


def tracking_section(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
    reference = reference_series(s, warnings)
    if reference is None:
        warnings.append("no reference recorded (/controller/reference, /controller/command): "
                        "tracking metrics left out")
        return None
    ref_t, ref_v = reference
    state, cmd = s.table("/plant/state"), s.table("/controller/command")
    if state is not None:
        stamps = state.publish_time_ns
        y = np.asarray(state["position_m"], dtype=float)
        period = int(np.median(np.diff(ref_t))) if len(ref_t) > 1 else 0
        # Only while the controller ran: before its first reference there is none to track.
        keep = (stamps >= ref_t[0]) & (stamps <= ref_t[-1] + period) & np.isfinite(y)
        stamps, y = stamps[keep], y[keep]
        r = ref_v[np.searchsorted(ref_t, stamps, side="right") - 1] if len(stamps) else y
        source = "/plant/state"
    elif cmd is not None and "measured_m" in cmd.columns:
        warnings.append("no /plant/state: tracking uses /controller/command (the measured "
                        "position the controller saw, at its period)")
        order = np.argsort(cmd.publish_time_ns, kind="stable")
        stamps = cmd.publish_time_ns[order]
        y = np.asarray(cmd["measured_m"], dtype=float)[order]
        r = np.asarray(cmd["reference_m"], dtype=float)[order]
        source = "/controller/command"
    else:
        warnings.append("no position recorded (/plant/state, /controller/command): tracking "
                        "metrics left out")
        return None
    if len(stamps) < 2:
        warnings.append("fewer than 2 position samples while the controller ran: tracking "
                        "metrics left out")
        return None
    if cmd is not None and "u" in cmd.columns:
        u = np.asarray(cmd["u"], dtype=float)
    elif state is not None and "valve_applied" in state.columns:
        u = np.asarray(state["valve_applied"], dtype=float)
    else:
        u = None
    t = (stamps - s.t0_ns) * 1e-9
    out = tracking_metrics(t, r, y, u)
    out.update(source=source, samples=len(t), start_s=float(t[0]), duration_s=float(t[-1] - t[0]))
    return out


def rtt_section(s: RecordedSession, warnings: list[str], quantum: float) -> tuple[Any, Any]:
    tab = s.table("/link/rtt")
    if tab is None or "rtt_s" not in tab.columns:
        warnings.append("no /link/rtt: RTT statistics left out")
        return None, None
    x = np.asarray(tab["rtt_s"], dtype=float)
    x = x[np.isfinite(x)]
    out: dict[str, Any] = {"n": int(x.size), **summary_stats(x, "s")}
    fit = None
    try:
        from hil.design.rtt import fit_shifted_gamma

        fit = fit_shifted_gamma(x, quantum)
    except DesignError as exc:
        warnings.append(f"no shifted-gamma fit of the RTT: {exc}")
    out["fit"] = None if fit is None else fit.to_dict()
    return out, fit


def netem_section(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
    tab = s.table("/netem/delay")
    if tab is None:
        warnings.append("no /netem/delay: injected delays left out")
        return None
    direction = tab["direction"]
    delay = np.asarray(tab["delay_s"], dtype=float)
    dropped = np.asarray(tab["dropped"], dtype=bool)
    reason = tab["reason"] if "reason" in tab.columns else np.full(len(tab), "", dtype=object)
    out: dict[str, Any] = {"n": len(tab), "dropped": int(dropped.sum())}
    for name in ("uplink", "downlink"):
        sel = direction == name
        n = int(sel.sum())
        d = delay[sel & ~dropped]
        d = d[np.isfinite(d)]
        out[name] = {
            "n": n, "mean_s": float(d.mean()) if d.size else None,
            "p50_s": float(np.percentile(d, 50)) if d.size else None,
            "p99_s": float(np.percentile(d, 99)) if d.size else None,
            "max_s": float(d.max()) if d.size else None,
            "dropped": int((sel & dropped).sum()),
            "dropped_fraction": float((sel & dropped).sum() / n) if n else None,
            # loss and partition are the injected faults; undeliverable frames had no
            # receiver (before a peer connected or after it left), which is not packet loss
            "dropped_by_reason": {str(k): int(v) for k, v in zip(
                *np.unique(reason[sel & dropped].astype(str), return_counts=True),
                strict=True)}}
    return out


def timing_section(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
    tab = s.table("/plant/timing")
    if tab is None:
        warnings.append("no /plant/timing: plant timing statistics left out")
        return None
    lat = np.asarray(tab["lateness_ns"], dtype=float) / 1e3
    comp = np.asarray(tab["compute_ns"], dtype=float) / 1e3
    ticks = len(tab)
    if "overruns_total" in tab.columns:
        overruns = int(np.nanmax(np.asarray(tab["overruns_total"], dtype=float)))
    else:
        overruns = int(np.asarray(tab["overrun"], dtype=bool).sum())
    seq = np.asarray(tab["seq"], dtype=np.int64)
    p50, p99, p999 = np.percentile(lat, [50, 99, 99.9])
    phases = {name[:-3]: np.asarray(tab[name], dtype=float) / 1e3 for name in
              ("receive_ns", "driver_ns", "send_ns", "record_ns") if name in tab.columns}
    return {
        "ticks": ticks, "lateness_mean_us": float(lat.mean()), "lateness_p50_us": float(p50),
        "lateness_p99_us": float(p99), "lateness_p999_us": float(p999),
        "lateness_max_us": float(lat.max()),
        "compute_p50_us": float(np.percentile(comp, 50)),
        "compute_p99_us": float(np.percentile(comp, 99)), "compute_max_us": float(comp.max()),
        "overruns": overruns, "overrun_fraction": overruns / ticks,
        # tick numbers the file does not hold (skipped ticks, or lost messages)
        "missing_ticks": int(seq.max() - seq.min() + 1 - len(np.unique(seq))),
        # where the tick's compute goes (recordings since the breakdown exists)
        "breakdown_us": {k: {"p50": float(np.percentile(v, 50)),
                             "p99": float(np.percentile(v, 99))} for k, v in phases.items()},
    }


def events_section(s: RecordedSession, warnings: list[str], report: ReplayReport) -> None:
    ev = s.table("/events")
    if ev is None:
        warnings.append("no /events: watchdog events and rejected frames left out")
        return
    t0 = s.t0_ns
    kinds, sources, details = ev["kind"], ev["source"], ev["detail"]
    counts = np.asarray(ev["count"], dtype=float)
    node_stats: dict[str, Any] = {}
    last_count: dict[tuple[str, str], int] = {}
    watchdog_events: list[dict[str, Any]] = []
    recorder_drops = 0
    for i, kind in enumerate(kinds):
        source = str(sources[i])
        if kind == "stats":
            parsed = decode_detail(str(details[i]))
            if isinstance(parsed, dict):
                node_stats[source] = parsed
        elif kind == "frame_rejected":
            key = (source, str(details[i]))
            n = int(counts[i]) if np.isfinite(counts[i]) else 1
            last_count[key] = max(last_count.get(key, 0), n)
        elif kind in ("watchdog_trip", "watchdog_clear"):
            watchdog_events.append({"t_s": (int(ev.publish_time_ns[i]) - t0) * 1e-9,
                                    "source": source, "kind": kind, "detail": details[i]})
        elif kind == "recorder_drop" and np.isfinite(counts[i]):
            recorder_drops += int(counts[i])
    trips = sum(e["kind"] == "watchdog_trip" for e in watchdog_events)
    stats_trips = [v.get("watchdog_trips") for v in node_stats.values()
                   if isinstance(v.get("watchdog_trips"), int)]
    report.watchdog = {
        "trips": max([trips, *stats_trips]),
        "clears": sum(e["kind"] == "watchdog_clear" for e in watchdog_events),
        "events": watchdog_events[:100]}
    by_source: dict[str, dict[str, int]] = {}
    origin = "none"
    for source, st in node_stats.items():
        if isinstance(st.get("rejected"), dict):
            by_source[source] = {str(k): int(v) for k, v in st["rejected"].items()}
            origin = "stats"
    for (source, reason), n in last_count.items():
        if source not in by_source or not isinstance(node_stats.get(source, {}).get("rejected"),
                                                      dict):
            by_source.setdefault(source, {})[reason] = n
            origin = "events" if origin == "none" else "stats+events"
    by_reason: dict[str, int] = {}
    for reasons in by_source.values():
        for reason, n in reasons.items():
            by_reason[reason] = by_reason.get(reason, 0) + n
    report.rejected_frames = {"total": sum(by_reason.values()), "by_reason": by_reason,
                              "by_source": by_source, "from": origin}
    report.node_stats = node_stats or None
    if report.recorder is not None:
        report.recorder["drop_events"] = recorder_drops


def watchdog_episodes(state: TopicTable) -> list[dict[str, Any]]:
    """Every stretch of /plant/state with the watchdog bit set, as the loop lived it.

    Per episode: `trip_ns` and `clear_ns` (stamps of the first tick with the bit and of the
    first without it again; None if the recording ends first), `closed_s`, `valve_max` (the
    largest |valve command| while closed: 0 for a safe plant), `excursion_m` (how far the
    piston moved while closed), `last_command_ns` (the last tick before the trip that took up
    a new command), `coast_m` (how far the piston moved from there to the trip, on the held
    command), `u_before` (the largest |valve command| in the 2 s before the trip) and
    `first_u` (the valve command of the first tick after it). The first stretch of a plant
    that starts with its valve closed, before any command, is left out."""
    stamp = np.asarray(state["stamp_ns"], dtype=np.int64)
    x = np.asarray(state["position_m"], dtype=float)
    u = np.asarray(state["valve_applied"], dtype=float)
    cmd = np.asarray(state["applied_seq"], dtype=np.int64)
    closed = (np.asarray(state["status"], dtype=np.int64) & STATUS_WATCHDOG) != 0
    edges = np.diff(closed.astype(np.int8), prepend=np.int8(0), append=np.int8(0))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    taken = np.flatnonzero((cmd > 0) & (np.diff(cmd, prepend=0) != 0))  # a new command
    out = []
    for i, j in zip(starts, ends, strict=True):
        before = taken[taken < i]
        if before.size == 0:
            continue  # closed since the start: no controller yet
        k = int(before[-1])
        window = (stamp >= stamp[i] - 2_000_000_000) & (stamp < stamp[i])
        out.append({
            "trip_ns": int(stamp[i]), "clear_ns": int(stamp[j]) if j < len(stamp) else None,
            "closed_s": (stamp[min(j, len(stamp) - 1)] - stamp[i]) / 1e9,
            "valve_max": float(np.abs(u[i:j]).max()),
            "excursion_m": float(np.abs(x[i:j] - x[i]).max()),
            "last_command_ns": int(stamp[k]),
            "coast_m": float(np.abs(x[k:i + 1] - x[k]).max()),
            "u_before": float(np.abs(u[window]).max()) if window.any() else None,
            "first_u": float(u[j]) if j < len(stamp) else None})
    return out


def recorder_section(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
    tab = s.table("/recorder/stats")
    if tab is None:
        warnings.append("no /recorder/stats: the recorders' drop counts are unknown")
        return None
    nodes: dict[str, dict[str, int]] = {}
    failed = tab.columns.get("failed")
    for i, node in enumerate(tab["node"]):  # log-time order: the last message per node wins
        nodes[str(node)] = {"written": int(tab["written"][i]), "dropped": int(tab["dropped"][i]),
                            "failed": int(failed[i]) if failed is not None
                            and failed[i] is not None else 0}
    dropped = sum(v["dropped"] for v in nodes.values())
    if dropped:
        warnings.append(f"the recorders dropped {dropped} messages (queue full): the file has "
                        "gaps")
    return {"nodes": nodes, "dropped": dropped, "drop_events": 0}
