"""`hil replay`: what a recorded session says, from its MCAP file(s) alone.

`analyse(paths)` reads one or more recordings (each node records its own file; a directory
stands for every ``*.mcap`` in it), merges their topics by log time and computes:

- tracking metrics per step (`hil.sim.metrics.tracking_metrics`): the position from /plant/state,
  the reference from /controller/reference held (zero-order) onto the /plant/state stamps, both
  wall-clock ns of the same host; without /plant/state, the reference and the measured position
  of /controller/command (what the controller saw, at its period);
- RTT statistics of /link/rtt and a fitted shifted gamma with its Kolmogorov–Smirnov statistic
  (`hil.design.rtt.fit_shifted_gamma`; the plant measures RTTs on its clock, so they are exact:
  quantum 0 unless told otherwise);
- the delays netem injected (/netem/delay), per direction;
- the plant's tick timing (/plant/timing), watchdog events and rejected frames (/events; the
  totals of rejected frames come from the nodes' final "stats" event when present, else from
  the largest running count per reason of the "frame_rejected" events), and the recorders' own
  drops (/recorder/stats, "recorder_drop" events);
- on request, the fitted RTT model through the design method (`refit_design`) and the offline
  model re-run with the recorded reference and delay sequence (`resimulate`).

Missing topics give partial results: their keys are None and `warnings` says why. A file whose
writer did not finish it raises `RecordingError` (from `hil.recording.read`), which says to run
`hil recover`.
"""

from __future__ import annotations

import datetime
import functools
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.errors import DesignError, HilError, RecordingError
from hil.core.jsonsafe import json_safe
from hil.law.profiles import Profile
from hil.protocol.status import STATUS_WATCHDOG
from hil.recording.read import TopicTable, read_metadata, read_tables, recording_info
from hil.sim.metrics import find_steps, tracking_metrics

__all__ = ["HeldProfile", "RecordedSession", "ReplayReport", "analyse", "load_recordings",
           "resolve_paths"]

#: A dropped frame in the resimulation: a delay long enough never to arrive.
NEVER_S = 1e6
#: Sessions with at least this many messages are read by several processes.
PARALLEL_MIN_MESSAGES = 400_000


# ---- loading ---------------------------------------------------------------------------------

def resolve_paths(paths: Any) -> list[Path]:
    """Files to read: each path as given, a directory as every ``*.mcap`` in it (sorted).

    Raises
    ------
    RecordingError
        A path that does not exist, or a directory without ``.mcap`` files.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise RecordingError(f"directory {p} holds no .mcap recordings")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise RecordingError(f"no such recording: {p}")
    if not out:
        raise RecordingError("no recording given")
    return out


def _decode(value: str) -> Any:
    """A metadata value: the recorder JSON-encodes non-strings; plain strings stay strings."""
    try:
        return json.loads(value)
    except ValueError:
        return value


@dataclass
class RecordedSession:
    """The recordings of one session, merged.

    Attributes
    ----------
    paths : list of Path
    tables : dict of str to TopicTable
        Every topic with at least one message, the files' messages merged in log-time order.
    metadata : dict of str to dict
        Metadata records by name, values JSON-decoded; the first file that has a name wins.
    file_metadata : dict of str to dict
        The same per file (by path), as stored (strings).
    """

    paths: list[Path]
    tables: dict[str, TopicTable]
    metadata: dict[str, dict[str, Any]]
    file_metadata: dict[str, dict[str, dict[str, str]]]

    def table(self, topic: str) -> TopicTable | None:
        """The topic's messages, None if no file has any."""
        return self.tables.get(topic)

    @functools.cached_property
    def t0_ns(self) -> int:
        """The time origin of every time in the analysis (tables, plots, CSV, JSON): the first
        reference step, the first sample of the controller's reference that differs from its
        start by more than the step threshold (`hil.sim.metrics.find_steps`); without a step, the
        first reference sample; without a reference, the first plant sample's stamp, else the
        first log time. `time_origin` says which."""
        return self.time_origin["t0_ns"]

    @functools.cached_property
    def time_origin(self) -> dict[str, Any]:
        """``t0_ns`` (wall-clock ns), ``t0_utc`` (ISO 8601) and ``basis`` (what t = 0 is)."""
        reference = _reference(self, [])
        t0, basis = None, ""
        if reference is not None and len(reference[0]):
            ref_t, ref_v = reference
            steps = find_steps(ref_v)
            if steps:
                t0, basis = int(ref_t[steps[0].start]), "first reference step"
            else:
                t0, basis = int(ref_t[0]), "first reference sample (no step)"
        if t0 is None:
            state = self.tables.get("/plant/state")
            if state is not None:
                t0, basis = int(state.publish_time_ns.min()), "first plant sample (no reference)"
            else:
                t0 = min((int(t.log_time_ns.min()) for t in self.tables.values()), default=0)
                basis = "first message (no reference, no plant state)"
        utc = datetime.datetime.fromtimestamp(t0 // 1_000_000_000, datetime.UTC).replace(
            microsecond=(t0 // 1000) % 1_000_000)
        return {"t0_ns": t0, "t0_utc": utc.isoformat().replace("+00:00", "Z"), "basis": basis}


def _merge(topic: str, parts: list[TopicTable]) -> TopicTable:
    if len(parts) == 1:
        return parts[0]
    log = np.concatenate([p.log_time_ns for p in parts])
    order = np.argsort(log, kind="stable")
    names = list(dict.fromkeys(name for p in parts for name in p.columns))

    def column(p: TopicTable, name: str) -> np.ndarray:
        if name in p.columns:
            return p.columns[name]
        return np.full(len(p), None, dtype=object)

    return TopicTable(
        topic=topic, log_time_ns=log[order],
        publish_time_ns=np.concatenate([p.publish_time_ns for p in parts])[order],
        sequence=np.concatenate([p.sequence for p in parts])[order],
        columns={n: np.concatenate([column(p, n) for p in parts])[order] for n in names})


def _read_tasks(files: list[Path], workers: int) -> tuple[list[tuple[Path, list[str] | None]],
                                                          int]:
    """What each reader reads: (file, topics or None for all), and the messages in all files.
    A large file's topics are split into `workers` groups of about equal message counts."""
    tasks: list[tuple[Path, list[str] | None]] = []
    total = 0
    for path in files:
        counts = recording_info(path).message_counts
        n_file = sum(counts.values())
        total += n_file
        if workers < 2 or n_file < PARALLEL_MIN_MESSAGES:
            tasks.append((path, None))
            continue
        groups: list[list[str]] = [[] for _ in range(workers)]
        load = [0] * workers
        for topic, n in sorted(counts.items(), key=lambda item: -item[1]):
            k = load.index(min(load))
            groups[k].append(topic)
            load[k] += n
        tasks.extend((path, g) for g in groups if g)
    return tasks, total


def _read_task(task: tuple[Path, list[str] | None]) -> dict[str, TopicTable]:
    return read_tables(task[0], task[1])


def load_recordings(paths: Any, *, workers: int | None = None) -> RecordedSession:
    """Read and merge recordings (files or directories, see `resolve_paths`).

    Parameters
    ----------
    paths : path or list of paths
    workers : int, optional
        Reader processes for long sessions (JSON decoding is CPU-bound; default: the number
        of CPUs, at most 4). Sessions under `PARALLEL_MIN_MESSAGES` messages are read in this
        process.

    Raises
    ------
    RecordingError
        A missing or unfinished file (the message says to run `hil recover`).
    """
    files = resolve_paths(paths)
    per_topic: dict[str, list[TopicTable]] = {}
    metadata: dict[str, dict[str, Any]] = {}
    file_metadata: dict[str, dict[str, dict[str, str]]] = {}
    for path in files:
        meta = read_metadata(path)  # also refuses an unfinished file, before any work
        file_metadata[str(path)] = meta
        for name, record in meta.items():
            metadata.setdefault(name, {k: _decode(v) for k, v in record.items()})
    workers = min(4, os.cpu_count() or 1) if workers is None else max(1, int(workers))
    tasks, total = _read_tasks(files, workers)
    if workers > 1 and len(tasks) > 1 and total >= PARALLEL_MIN_MESSAGES:
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks))) as pool:
            results = list(pool.map(_read_task, tasks))
    else:
        results = [_read_task(task) for task in tasks]
    for result in results:
        for topic, table in result.items():
            if len(table):
                per_topic.setdefault(topic, []).append(table)
    tables = {topic: _merge(topic, parts) for topic, parts in per_topic.items()}
    return RecordedSession(files, tables, metadata, file_metadata)


# ---- the report ------------------------------------------------------------------------------

@dataclass
class ReplayReport:
    """What `analyse` found. Sections are None when their topics are absent (`warnings` says
    why). `to_dict()` is the JSON of `hil replay --json`.

    Attributes
    ----------
    files : list of str
    topics : dict of str to int
        Messages per topic (merged over the files).
    duration_s : float
        From the first to the last log time.
    time_origin : dict
        What t = 0 is in every time of the report (`RecordedSession.time_origin`): the first
        reference step, as wall-clock ns and UTC.
    tracking, rtt, netem, timing, watchdog, rejected_frames, recorder : dict or None
    node_stats : dict or None
        Each node's final "stats" event (by source), as the node wrote it.
    design : dict or None
        The controller configuration the session ran with (metadata "design").
    refit : dict or None
        Session and redesigned gains and margins (`refit_design=True`).
    resimulation : dict or None
        Model fidelity (`resimulate=True`).
    warnings : list of str
    session : RecordedSession
        The data, for plots and CSV export (not in `to_dict`).
    rtt_fit : GammaFit or None
        The fitted RTT model (also in `rtt["fit"]`).
    """

    files: list[str]
    topics: dict[str, int]
    duration_s: float
    time_origin: dict[str, Any] = field(default_factory=dict)
    tracking: dict[str, Any] | None = None
    rtt: dict[str, Any] | None = None
    netem: dict[str, Any] | None = None
    timing: dict[str, Any] | None = None
    watchdog: dict[str, Any] | None = None
    rejected_frames: dict[str, Any] | None = None
    recorder: dict[str, Any] | None = None
    node_stats: dict[str, Any] | None = None
    design: dict[str, Any] | None = None
    refit: dict[str, Any] | None = None
    resimulation: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)
    session: RecordedSession | None = field(default=None, repr=False)
    rtt_fit: Any = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """Nested, JSON-ready (SI units, fractions; non-finite numbers become None)."""
        keys = ("files", "topics", "duration_s", "time_origin", "tracking", "rtt", "netem",
                "timing", "watchdog", "rejected_frames", "recorder", "node_stats", "design",
                "refit", "resimulation", "warnings")
        return json_safe({k: getattr(self, k) for k in keys})




def _stats(x: np.ndarray, unit: str) -> dict[str, float | None]:
    """mean, std, min, p50, p95, p99, max of the finite values, keys suffixed with the unit."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    names = ("mean", "std", "min", "p50", "p95", "p99", "max")
    if x.size == 0:
        return {f"{n}_{unit}": None for n in names}
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    values = (x.mean(), x.std(), x.min(), p50, p95, p99, x.max())
    return {f"{n}_{unit}": float(v) for n, v in zip(names, values, strict=True)}


# ---- the sections ----------------------------------------------------------------------------

def _reference(s: RecordedSession, warnings: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
    """(stamps in ns, reference in m) of the controller's reference, sorted by stamp."""
    ref = s.table("/controller/reference")
    cmd = s.table("/controller/command")
    if ref is not None and "reference_m" in ref.columns:
        t, r = ref.publish_time_ns, ref["reference_m"]
    elif cmd is not None and "reference_m" in cmd.columns:
        warnings.append("no /controller/reference: the reference comes from "
                        "/controller/command's reference_m")
        t, r = cmd.publish_time_ns, cmd["reference_m"]
    else:
        return None
    order = np.argsort(t, kind="stable")
    return t[order], np.asarray(r, dtype=float)[order]


def _tracking(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
    reference = _reference(s, warnings)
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


def _rtt(s: RecordedSession, warnings: list[str], quantum: float) -> tuple[Any, Any]:
    tab = s.table("/link/rtt")
    if tab is None or "rtt_s" not in tab.columns:
        warnings.append("no /link/rtt: RTT statistics left out")
        return None, None
    x = np.asarray(tab["rtt_s"], dtype=float)
    x = x[np.isfinite(x)]
    out: dict[str, Any] = {"n": int(x.size), **_stats(x, "s")}
    fit = None
    try:
        from hil.design.rtt import fit_shifted_gamma

        fit = fit_shifted_gamma(x, quantum)
    except DesignError as exc:
        warnings.append(f"no shifted-gamma fit of the RTT: {exc}")
    out["fit"] = None if fit is None else fit.to_dict()
    return out, fit


def _netem(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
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


def _timing(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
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


def _events(s: RecordedSession, warnings: list[str], report: ReplayReport) -> None:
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
            parsed = _decode(str(details[i]))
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


def _recorder(s: RecordedSession, warnings: list[str]) -> dict[str, Any] | None:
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


# ---- design and resimulation -----------------------------------------------------------------

def _controller_config(design: dict[str, Any]) -> Any:
    from dataclasses import fields

    from hil.law.pid2dof import ControllerConfig

    known = {f.name for f in fields(ControllerConfig)}
    return ControllerConfig(**{k: v for k, v in design.items() if k in known})


def refit_design(fit: Any, design: dict[str, Any] | None, params: Any = None) -> dict[str, Any]:
    """Run the design method on the fitted RTT model (τ_nom its mean, τ_max its quantile) and
    set the redesigned gains and margins beside the session's, both on the same delayed plant.

    Raises
    ------
    DesignError
        If the design method finds no admissible design.
    """
    from hil.design.loop import Loop
    from hil.design.margins import compute_margins
    from hil.design.plant import DelayedPlant
    from hil.design.robust import exact_robust_stability
    from hil.design.run import run_design

    result = run_design(params=params, rtt_model=fit)
    gain_range = result.plant.gain_range
    plant = DelayedPlant(result.plant.num, result.plant.den, result.tau_nom)

    tw = result.twodof
    redesigned = {"kp": result.pid.kp, "ki": result.pid.ki, "kd": result.pid.kd,
                  "derivative_tf": result.pid.tf, "b": tw.b,
                  "tau_sp": tw.tau_sp, "omega0": tw.omega0, "ms": result.pid.ms_achieved,
                  "margins": result.margins.to_dict(),
                  "robust_to_tau_max": result.robust.exact_holds,
                  "worst_delay_margin_s": result.robust.exact_worst_delay_margin_s}
    session = None
    if design is not None and all(k in design for k in ("kp", "ki", "kd")):
        # The session's gains on the design's own loop (no Fn), as the redesign's are.
        kp, ki, kd = (float(design[k]) for k in ("kp", "ki", "kd"))
        loop = Loop(plant=plant, kp=kp, ki=ki, kd=kd,
                    derivative_tf=float(design.get("derivative_tf", 0.0)))
        ms = float(np.max(np.abs(1.0 / (1.0 + loop.response(loop.grid())))))
        holds, worst, _ = exact_robust_stability(loop, result.tau_max, gain_range)
        session = {"kp": kp, "ki": ki, "kd": kd,
                   **{k: design.get(k) for k in ("b", "tau_sp", "omega0")}, "ms": ms,
                   "margins": compute_margins(loop, gain_range).to_dict(),
                   "robust_to_tau_max": holds, "worst_delay_margin_s": worst}
    return {"tau_nom_s": result.tau_nom, "tau_max_s": result.tau_max,
            "tau_max_quantile": result.tau_max_quantile, "gain_range": list(gain_range),
            "session": session, "redesigned": redesigned}


def _design_command(s: RecordedSession, rtt_quantum: float) -> str:
    """The `hil design` command that makes the redesign from the recording itself (with the
    shipped plant: `hil replay --params` adds its own)."""
    import shlex

    with_rtt = [p for p in s.paths if recording_info(p).message_counts.get("/link/rtt")]
    if len(with_rtt) == 1:
        source = str(with_rtt[0])
    else:
        folders = {p.parent for p in with_rtt}
        source = str(folders.pop()) if len(folders) == 1 else str(with_rtt[0])
    words = ["hil", "design", "--rtt-samples", source]
    if rtt_quantum:
        words += ["--rtt-quantum", f"{rtt_quantum:g}"]
    return shlex.join(words + ["--out", "redesigned.toml"])


@dataclass(frozen=True, eq=False)
class HeldProfile(Profile):
    """A recorded reference: each sample held until the next (zero-order hold), the first one
    before it. Not a spec string: `spec` only names it."""

    times: np.ndarray
    positions: np.ndarray
    name: str = "recorded"

    @property
    def spec(self) -> str:
        return f"held:{self.name}"

    def _eval(self, t: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.times, t, side="right") - 1
        return self.positions[np.maximum(idx, 0)]

    def bounds(self) -> tuple[float, float]:
        return float(self.positions.min()), float(self.positions.max())


def _sim_settings(s: RecordedSession) -> dict[str, Any]:
    """tick_s, seed, plant, integrator, substeps from the session metadata: `hil sim --record`
    stores its SimSettings, the nodes their session configuration."""
    meta = s.metadata.get("session", {})
    out: dict[str, Any] = {}
    if isinstance(meta.get("settings"), dict):
        out = {k: v for k, v in meta["settings"].items()
               if k in ("tick_s", "seed", "plant", "integrator", "substeps")}
    else:
        plant = meta.get("plant") if isinstance(meta.get("plant"), dict) else {}
        sess = meta.get("session") if isinstance(meta.get("session"), dict) else {}
        out = {k: plant[k] for k in ("tick_s", "integrator", "substeps") if k in plant}
        if "seed" in sess:
            out["seed"] = sess["seed"]
    return out


def _by_seq(values: np.ndarray, seq: np.ndarray, n: int) -> np.ndarray:
    """values[k] placed at index seq[k] − 1 (1-based sequence numbers) of an array of n."""
    out = np.full(n, np.nan)
    ok = (seq >= 1) & (seq <= n)
    out[seq[ok] - 1] = values[ok]
    return out


def resimulate(s: RecordedSession, params: Any = None,
               warnings: list[str] | None = None) -> dict[str, Any]:
    """Run `hil.sim.engine.simulate` with the recorded controller configuration, reference and delay
    sequence, and compare its position with the recorded one (model fidelity).

    Raises
    ------
    HilError
        If a topic or metadata record it needs is missing.
    """
    from hil.sim.engine import SimSettings, simulate

    warnings = [] if warnings is None else warnings
    state, netem = s.table("/plant/state"), s.table("/netem/delay")
    design = s.metadata.get("design")
    missing = [name for name, v in (("/plant/state", state), ("/netem/delay", netem),
                                    ("metadata 'design'", design)) if v is None]
    reference = _reference(s, [])
    if reference is None:
        missing.append("/controller/reference")
    if missing:
        raise RecordingError(f"cannot resimulate: the recording has no {', '.join(missing)}")
    assert state is not None and netem is not None and design is not None
    controller = _controller_config(design)
    given = _sim_settings(s)
    seq = np.asarray(state["seq"], dtype=np.int64)
    if "tick_s" not in given:
        given["tick_s"] = float(np.median(np.diff(state.publish_time_ns))) * 1e-9
        warnings.append(f"resimulation: no tick in the session metadata, using the median "
                        f"sample interval {given['tick_s']:.6g} s")
    tick = float(given["tick_s"])
    ratio = round(controller.period_s / tick)
    # The simulation starts with the controller's first period (the nodes may start apart:
    # the plant idles until commands come) and ends with its last.
    ref_t, ref_v = reference
    cmd = s.table("/controller/command")
    ctrl_t = cmd.publish_time_ns if cmd is not None else ref_t
    # Where the controller's first and last periods fall among the plant's ticks: by the
    # plant's stamps, since a late plant (overruns) is behind its nominal tick times.
    at = np.minimum(np.searchsorted(state.publish_time_ns, [ctrl_t.min(), ctrl_t.max()]),
                    len(seq) - 1)
    offset = int(seq[at[0]]) - 1
    n_ticks = min(int(seq.max()) - offset, int(seq[at[1]]) - offset + ratio)
    if n_ticks < ratio:
        raise RecordingError("cannot resimulate: the plant recorded less than one controller "
                             "period while the controller ran")
    n_ctrl = (n_ticks + ratio - 1) // ratio

    # The channel: uplink frame_seq = the sample's seq (sample k at tick k-1), downlink
    # frame_seq = the command's seq; a dropped frame never arrives.
    direction = netem["direction"]
    frame_seq = np.asarray(netem["frame_seq"], dtype=np.int64)
    delay = np.where(np.asarray(netem["dropped"], dtype=bool), NEVER_S,
                     np.asarray(netem["delay_s"], dtype=float))
    channel = []
    for name, n, shift in (("uplink", n_ticks, offset), ("downlink", n_ctrl, 0)):
        sel = direction == name
        d = _by_seq(delay[sel], frame_seq[sel] - shift, n)
        gap = ~np.isfinite(d)
        if gap.all():
            raise RecordingError(f"cannot resimulate: /netem/delay has no {name} frames")
        if gap.any():
            fill = float(np.median(d[~gap]))
            warnings.append(f"resimulation: {int(gap.sum())} of {n} {name} delays not "
                            f"recorded, set to the median {fill:.6g} s")
            d[gap] = fill
        channel.append(d[None, :])

    # The reference on the simulation's period grid, from its first period.
    period = controller.period_s
    times = np.round((ref_t - int(ctrl_t.min())) * 1e-9 / period) * period
    times, first = np.unique(times, return_index=True)
    profile = HeldProfile(times, ref_v[first], name=f"{len(times)} recorded samples")

    kind = str(given.get("plant", "nonlinear"))
    settings = SimSettings(
        duration_s=n_ticks * tick, tick_s=tick, seed=int(given.get("seed", 0)), runs=1,
        plant=kind,  # type: ignore[arg-type]
        integrator=str(given.get("integrator", "semi-implicit")),
        substeps=int(given.get("substeps", 10)))
    tf = None
    if kind == "linear":
        from hil.plant.linearize import linearize
        from hil.plant.params import HydraulicParams

        lin = linearize(params or HydraulicParams.default())
        tf = (lin.num, lin.den)
    result = simulate(controller, settings, params=params, linear_tf=tf,
                      channel=(channel[0], channel[1]), profile=profile)
    recorded = _by_seq(np.asarray(state["position_m"], dtype=float), seq - offset, n_ticks)
    err = result.position[0] - recorded
    err = err[np.isfinite(err)]
    out: dict[str, Any] = {
        # where the resimulation starts (the controller's first period), from t = 0
        "ticks": int(err.size), "periods": n_ctrl,
        "start_s": (int(state.publish_time_ns[at[0]]) - s.t0_ns) * 1e-9,
        "position_error_max_m": float(np.abs(err).max()) if err.size else None,
        "position_error_rms_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
        "settings": {"tick_s": tick, "seed": settings.seed, "plant": kind,
                     "integrator": settings.integrator, "substeps": settings.substeps}}
    if cmd is not None and "u" in cmd.columns:
        cseq = np.asarray(cmd["seq"], dtype=np.int64)
        du = result.command_u[0] - _by_seq(np.asarray(cmd["u"], dtype=float), cseq, n_ctrl)
        du = du[np.isfinite(du)]
        out["command_error_max"] = float(np.abs(du).max()) if du.size else None
    if kind == "nonlinear" and "valve_applied" in state.columns:
        out["plant_replay"] = _plant_replay(state, params, settings)
    return out


def _plant_replay(state: TopicTable, params: Any, settings: Any) -> dict[str, Any]:
    """The model alone: driven tick by tick with the valve commands the plant recorded, from
    the plant's first tick (at rest), against the positions it recorded. What remains is the
    model's own error against the plant (none for the simulated cylinder, which is the same
    model; a real target's model mismatch otherwise), apart from every timing of the loop."""
    from hil.plant.model import Cylinder
    from hil.plant.params import HydraulicParams

    seq = np.asarray(state["seq"], dtype=np.int64)
    u = np.asarray(state["valve_applied"], dtype=float)
    x = np.asarray(state["position_m"], dtype=float)
    if seq[0] != 1 or np.any(np.diff(seq) != 1):
        return {"skipped": "the recording does not hold every tick from the first"}
    cyl = Cylinder(params or HydraulicParams.default(), tick_s=settings.tick_s,
                   substeps=settings.substeps, integrator=settings.integrator,
                   initial_position=float(x[0]), seed=settings.seed)
    model = np.empty(len(x))
    for k in range(len(x)):
        model[k] = cyl.measure()
        cyl.step(u[k])
    err = model - x
    return {"ticks": len(x), "position_error_max_m": float(np.abs(err).max()),
            "position_error_rms_m": float(np.sqrt(np.mean(err ** 2)))}


# ---- the whole analysis ----------------------------------------------------------------------

def analyse(paths: Any, *, refit: bool = False, resim: bool = False, rtt_quantum: float = 0.0,
            params: Any = None, workers: int | None = None) -> ReplayReport:
    """Analyse a recorded session.

    Parameters
    ----------
    paths : path or list of paths
        MCAP files, or directories (every ``*.mcap`` in them); their topics are merged.
    refit : bool
        Also run the design method on the fitted RTT model (`refit_design`; a few seconds).
    resim : bool
        Also re-run the offline model with the recorded reference and delays (`resimulate`).
    rtt_quantum : float
        Quantisation of the recorded RTTs for the fit (s); 0: exact (the plant's own clock).
    params : HydraulicParams, optional
        The plant for `refit` and `resim` (default the shipped set).
    workers : int, optional
        Reader processes for long sessions (see `load_recordings`).

    Returns
    -------
    ReplayReport

    Raises
    ------
    RecordingError
        A missing or unfinished file (run `hil recover`).
    """
    s = load_recordings(paths, workers=workers)
    warnings: list[str] = []
    counts = {topic: len(t) for topic, t in sorted(s.tables.items())}
    if s.tables:
        start = min(int(t.log_time_ns.min()) for t in s.tables.values())
        end = max(int(t.log_time_ns.max()) for t in s.tables.values())
        duration = (end - start) * 1e-9
    else:
        duration = 0.0
        warnings.append("the recording holds no messages")
    for path, meta in s.file_metadata.items():
        if "recovery" in meta:
            warnings.append(f"{path} was rebuilt by `hil recover`: what its writer had not "
                            "flushed when it died is missing")
    report = ReplayReport(files=[str(p) for p in s.paths], topics=counts, duration_s=duration,
                          time_origin=s.time_origin, session=s)
    report.design = s.metadata.get("design")
    report.tracking = _tracking(s, warnings)
    report.rtt, report.rtt_fit = _rtt(s, warnings, rtt_quantum)
    report.netem = _netem(s, warnings)
    report.timing = _timing(s, warnings)
    report.recorder = _recorder(s, warnings)
    _events(s, warnings, report)
    state = s.table("/plant/state")
    if report.watchdog is not None and state is not None:
        report.watchdog["episodes"] = [
            {"trip_s": (e["trip_ns"] - s.t0_ns) * 1e-9, **e}
            for e in watchdog_episodes(state)[:100]]
    if report.design is None:
        warnings.append("no 'design' metadata: the session's controller configuration is "
                        "unknown")
    if refit:
        if report.rtt_fit is None:
            warnings.append("no RTT fit: the design cannot be refitted")
        else:
            try:
                report.refit = refit_design(report.rtt_fit, report.design, params)
                report.refit["command"] = _design_command(s, rtt_quantum)
            except DesignError as exc:
                warnings.append(f"the design method failed on the fitted RTT model: {exc}")
    if resim:
        try:
            report.resimulation = resimulate(s, params, warnings)
        except HilError as exc:
            warnings.append(str(exc))
    report.warnings = warnings
    return report


# ---- export: CSV and figures -----------------------------------------------------------------

def _csv_cell(value: Any) -> Any:
    if isinstance(value, dict | list):
        return json.dumps(value)
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return value


def write_csv(s: RecordedSession, directory: str | Path) -> list[Path]:
    """One CSV per topic (``plant_state.csv`` for /plant/state): t_s (seconds from the first
    reference step, by the message's own stamp), log_time_ns, publish_time_ns (wall clock),
    then the message fields; nested values as JSON, null as an empty cell. ``time_origin.json``
    beside them says what t = 0 is, in wall-clock ns and UTC (`RecordedSession.time_origin`).
    ``hil design --rtt-samples DIR`` reads ``link_rtt.csv``'s rtt_s column."""
    import csv

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    t0 = s.t0_ns
    for topic, tab in sorted(s.tables.items()):
        path = out / (topic.strip("/").replace("/", "_") + ".csv")
        names = list(tab.columns)
        t_s = [f"{v:.9f}" for v in ((tab.publish_time_ns - t0) * 1e-9).tolist()]
        columns = [t_s, tab.log_time_ns.tolist(), tab.publish_time_ns.tolist()]
        for name in names:
            col = tab.columns[name]
            col = col.tolist()
            if tab.columns[name].dtype == object or tab.columns[name].dtype.kind == "f":
                col = [_csv_cell(v) for v in col]
            columns.append(col)
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["t_s", "log_time_ns", "publish_time_ns", *names])
            writer.writerows(zip(*columns, strict=True))
        paths.append(path)
    origin = out / "time_origin.json"
    origin.write_text(json.dumps({**s.time_origin, "recordings": [str(p) for p in s.paths]},
                                 indent=2) + "\n")
    paths.append(origin)
    return paths


def _session_setting(s: RecordedSession, section: str, key: str) -> Any:
    """A value of the session configuration the recording carries (metadata "session"), or
    None: `hil lab` and the nodes write the whole session, `hil sim --record` a summary."""
    meta = s.metadata.get("session") or {}
    part = meta.get(section)
    value = part.get(key) if isinstance(part, dict) else meta.get(key)
    return None if value in (None, "") else value


def figures(report: ReplayReport) -> dict[str, Any]:
    """The figures of the recording, by file name, as matplotlib Figures (`write_plots` saves
    them): ``response.png`` (paper Figs. 8–10, `hil.analysis.plots.response_figure`), when a
    reference
    and a position were recorded; ``rtt_histogram.png`` (Fig. 4: histogram and CDFs against
    the fitted shifted gamma, `hil.analysis.plots.rtt_figure`), with /link/rtt; ``lateness.png``
    (the plant's tick lateness against its period, `hil.analysis.plots.lateness_figure`), with
    /plant/timing. Every time is in seconds from the first reference step (`t0_ns`)."""
    from hil.analysis.plots import controller_line, lateness_figure, response_figure, rtt_figure
    from hil.channel import PAPER_TAU_MAX_S

    s = report.session
    assert s is not None, "figures need the report of analyse()"
    t0 = s.t0_ns
    tick_s = float(_session_setting(s, "plant", "tick_s") or 5e-4)
    out: dict[str, Any] = {}
    rtt = s.table("/link/rtt")
    if rtt is not None and "rtt_s" in rtt.columns:
        out["rtt_histogram.png"] = rtt_figure(
            np.asarray(rtt["rtt_s"], dtype=float), report.rtt_fit, quantum=tick_s,
            title=f"RTT distribution (paper Fig. 4), {len(rtt)} round trips")
    state, cmd = s.table("/plant/state"), s.table("/controller/command")
    reference = _reference(s, [])
    if reference is not None and (state is not None or cmd is not None):
        ref_t, ref_v = reference
        if state is not None:
            stamps = state.publish_time_ns
            y = np.asarray(state["position_m"], dtype=float)
        else:
            assert cmd is not None
            stamps = cmd.publish_time_ns
            y = np.asarray(cmd["measured_m"], dtype=float)
        # while the controller ran, as the tracking metrics count (`_tracking`): the plant's
        # time alone before it says nothing about the loop
        period = int(np.median(np.diff(ref_t))) if len(ref_t) > 1 else 0
        keep = (stamps >= ref_t[0]) & (stamps <= ref_t[-1] + period)
        stamps, y = stamps[keep], y[keep]
        t = (stamps - t0) * 1e-9
        r = ref_v[np.maximum(np.searchsorted(ref_t, stamps, side="right") - 1, 0)]
        u_t = u = filtered_t = filtered = None
        if cmd is not None and "u" in cmd.columns:
            u_t, u = (cmd.publish_time_ns - t0) * 1e-9, np.asarray(cmd["u"], dtype=float)
        ref = s.table("/controller/reference")
        design = report.design or {}
        fsp = bool(design.get("setpoint_filter", True)) and float(design.get("tau_sp") or 0) > 0
        if ref is not None and fsp and "filtered_reference_m" in ref.columns:
            filtered_t = (ref.publish_time_ns - t0) * 1e-9
            filtered = np.asarray(ref["filtered_reference_m"], dtype=float)
        rtt_t = rtt_v = None
        if rtt is not None and "rtt_s" in rtt.columns:
            rtt_t = (rtt.publish_time_ns - t0) * 1e-9
            rtt_v = np.asarray(rtt["rtt_s"], dtype=float)
        delay = _session_setting(s, "netem", "delay") or "delay model not recorded"
        scenario = _session_setting(s, "session", "scenario")
        transport = _session_setting(s, "link", "transport")
        what = ", ".join(x for x in (f"scenario {scenario}" if scenario else "",
                                     f"over {transport}" if transport else "") if x)
        folders = {str(Path(p).parent) for p in report.files}
        names = ", ".join(Path(p).stem for p in report.files)
        names = f"{folders.pop()} ({names})" if len(folders) == 1 else names
        out["response.png"] = response_figure(
            t, r, y, steps=(report.tracking or {}).get("per_step") or [],
            filtered_t=filtered_t, filtered_reference=filtered, u_t=u_t, u=u, rtt_t=rtt_t,
            rtt_s=rtt_v, tau_max_s=PAPER_TAU_MAX_S,
            title=f"hil replay{f' ({what})' if what else ''}: {names}\n"
                  f"RTT {delay};  {controller_line(report.design)}")
    timing = s.table("/plant/timing")
    if timing is not None:
        out["lateness.png"] = lateness_figure(
            np.asarray(timing["lateness_ns"], dtype=float) / 1e3, period_us=tick_s * 1e6,
            overruns=None if report.timing is None else report.timing["overruns"])
    return out


def write_plots(report: ReplayReport, directory: str | Path) -> list[Path]:
    """Write `figures(report)` into the directory as PNG; returns the files written."""
    from hil.core.figures import save

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    return [save(fig, out / name) for name, fig in figures(report).items()]
