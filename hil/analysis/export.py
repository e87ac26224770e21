"""A replay's CSV tables and figures."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis.load import RecordedSession, reference_series
from hil.analysis.report import ReplayReport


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
    reference = reference_series(s, [])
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
