"""`hil replay`: what a recorded session says, from its MCAP file(s) alone.

`analyse(paths)` reads one or more recordings (each node records its own file; a directory
stands for every ``*.mcap`` in it), merges their topics by log time, moves the controller's
and netem's stamps onto the plant's clock (`hil.analysis.clocks`: each file's clock offset,
estimated from the frames, NTP-style) and computes:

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

from typing import Any

from hil.analysis.clocks import clocks_section
from hil.analysis.load import load_recordings
from hil.analysis.refit import design_command, refit_design
from hil.analysis.report import ReplayReport
from hil.analysis.resim import resimulate
from hil.analysis.sections import (
    events_section,
    netem_section,
    recorder_section,
    rtt_section,
    timing_section,
    tracking_section,
    watchdog_episodes,
)
from hil.core.errors import DesignError, HilError

__all__ = ["analyse"]


def analyse(paths: Any, *, refit: bool = False, resim: bool = False, rtt_quantum: float = 0.0,
            params: Any = None, workers: int | None = None,
            align_clocks: bool = True) -> ReplayReport:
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
    align_clocks : bool
        Move the controller's and netem's stamps onto the plant's clock by the offsets
        estimated from the frames (`hil.analysis.clocks`); False: estimate and report them
        only, the stamps as recorded.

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
    # first: every time computed below is on the plant's clock
    clocks = clocks_section(s, warnings, apply=align_clocks)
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
    report.clocks = clocks
    report.design = s.metadata.get("design")
    report.tracking = tracking_section(s, warnings)
    report.rtt, report.rtt_fit = rtt_section(s, warnings, rtt_quantum)
    report.netem = netem_section(s, warnings)
    report.timing = timing_section(s, warnings)
    report.recorder = recorder_section(s, warnings)
    events_section(s, warnings, report)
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
                report.refit["command"] = design_command(s, rtt_quantum)
            except DesignError as exc:
                warnings.append(f"the design method failed on the fitted RTT model: {exc}")
    if resim:
        try:
            report.resimulation = resimulate(s, params, warnings)
        except HilError as exc:
            warnings.append(str(exc))
    report.warnings = warnings
    return report
