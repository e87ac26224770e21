"""The result of `hil replay`: a `ReplayReport`, its sections as plain values."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.analysis.load import RecordedSession
from hil.core.jsonsafe import json_safe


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
    clocks : dict or None
        Each node's clock offset from the plant's, estimated from the frames, and whether it
        was applied (`hil.analysis.clocks.clocks_section`); the one-way delays on the plant's
        clock.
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
    clocks: dict[str, Any] | None = None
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
        keys = ("files", "topics", "duration_s", "time_origin", "clocks", "tracking", "rtt",
                "netem", "timing", "watchdog", "rejected_frames", "recorder", "node_stats",
                "design", "refit", "resimulation", "warnings")
        return json_safe({k: getattr(self, k) for k in keys})




def summary_stats(x: np.ndarray, unit: str) -> dict[str, float | None]:
    """mean, std, min, p50, p95, p99, max of the finite values, keys suffixed with the unit."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    names = ("mean", "std", "min", "p50", "p95", "p99", "max")
    if x.size == 0:
        return {f"{n}_{unit}": None for n in names}
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    values = (x.mean(), x.std(), x.min(), p50, p95, p99, x.max())
    return {f"{n}_{unit}": float(v) for n, v in zip(names, values, strict=True)}
