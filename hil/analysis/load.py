"""Loading a recorded session: one or more MCAP files (a directory stands for every ``*.mcap``
in it), their topics merged by log time, read by several processes when large; and the
reference series every section times itself by."""

from __future__ import annotations

import datetime
import functools
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.errors import RecordingError
from hil.recording.read import TopicTable, read_metadata, read_tables, recording_info
from hil.sim.metrics import find_steps

#: Sessions with at least this many messages are read by several processes.
PARALLEL_MIN_MESSAGES = 400_000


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


def decode_detail(value: str) -> Any:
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
        reference = reference_series(self, [])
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
            metadata.setdefault(name, {k: decode_detail(v) for k, v in record.items()})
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


def reference_series(s: RecordedSession,
                     warnings: list[str]) -> tuple[np.ndarray, np.ndarray] | None:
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
