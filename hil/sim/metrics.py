"""Tracking metrics of a position response, shared by `hil sim` and `hil replay`.

The reference is split into segments at its steps (jumps larger than `step_threshold` m). In
each segment the response is normalised, e = (y − r_before)/(r_after − r_before), and:

- overshoot: max(0, max e − 1), as a fraction of the step;
- rise_time_s: time from e >= 0.1 to e >= 0.9 (per step, `rise_start_s` says when, from the
  step, e first reached 0.1, so a figure can mark the rise where it was measured);
- settling_time_2_s / settling_time_5_s: last time |e − 1| exceeds the band, from the step
  (None if the response is not inside the band at the end of the segment);
- steady_state_error_m: mean of y − r_after over the last 10 % of the segment;
- oscillations: how often the response swings through the target from one side of the 2 %
  band to the other (0 for a monotone approach, 1 for a single overshoot that then settles,
  more for ringing): the sign changes of its excursions outside the band, the approach from
  the old level counting as the first excursion.

A last segment cut short by the end of the record is left out (`find_steps`).

Over all steps: the worst overshoot, the mean rise time, the worst settling times and the
largest |steady-state error|. IAE = ∫|r − y| dt over the whole record; u_peak and u_rms of the
valve command. A run counts as unstable when a step never settles into the 5 % band, and as
undamped when in some step the error does not die out: its largest |e − 1| over the last
quarter of the segment is outside the 5 % band and at least 0.8 of that over the second
quarter (an oscillation that grows, or one the valve's limits hold at a steady amplitude,
rather than a loop that is only slow to settle).

Arrays may carry a leading run axis: y of shape (runs, n) gives one value per run.
`per_step` lists each step's own values (start time, levels, the five step metrics and
`rise_start_s`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

UNDAMPED_RATIO = 0.8  # the envelope over a step's last quarter / over its second quarter
METRIC_NAMES = ("overshoot", "rise_time_s", "settling_time_2_s", "settling_time_5_s",
                "steady_state_error_m", "iae", "u_peak", "u_rms")


@dataclass
class StepSegment:
    start: int
    stop: int
    before: float
    after: float


def find_steps(reference: np.ndarray, step_threshold: float = 1e-3) -> list[StepSegment]:
    """Segments of a (1-D) reference that start with a jump larger than the threshold.

    A last segment cut short by the end of the record (shorter than half of every segment
    before it) is left out: it had no time to settle, which says nothing about the loop."""
    r = np.asarray(reference, dtype=float)
    jumps = np.flatnonzero(np.abs(np.diff(r)) > step_threshold) + 1
    segments = []
    for k, start in enumerate(jumps):
        stop = int(jumps[k + 1]) if k + 1 < len(jumps) else len(r)
        segments.append(StepSegment(int(start), stop, float(r[start - 1]), float(r[start])))
    if len(segments) >= 2:
        last = segments[-1]
        if 2 * (last.stop - last.start) < min(g.stop - g.start for g in segments[:-1]):
            segments.pop()
    return segments


def oscillations(e: np.ndarray, band: float = 0.02) -> np.ndarray:
    """Swings through the target of normalised responses e (runs, n): sign changes of e − 1
    over the samples outside the band (module docstring)."""
    d = e - 1.0
    side = np.where(d > band, 1, np.where(d < -band, -1, 0))
    out = np.zeros(e.shape[0], dtype=np.int64)
    for r in range(e.shape[0]):
        outside = side[r][side[r] != 0]
        out[r] = int(np.count_nonzero(np.diff(outside))) if outside.size else 0
    return out


def _first_index(mask: np.ndarray) -> np.ndarray:
    """Index of the first True along the last axis; -1 where there is none."""
    idx = np.argmax(mask, axis=-1)
    return np.where(mask.any(axis=-1), idx, -1)


def tracking_metrics(t: np.ndarray, reference: np.ndarray, position: np.ndarray,
                     command: np.ndarray | None = None, *,
                     step_threshold: float = 1e-3) -> dict[str, Any]:
    """Metrics of one response (1-D arrays) or of many (position/command of shape (runs, n)).

    Returns a dict of floats (1-D input) or of arrays with one value per run, plus
    `unstable` (bool per run) and `steps` (number of steps analysed).
    """
    t = np.asarray(t, dtype=float)
    r = np.asarray(reference, dtype=float)
    y = np.atleast_2d(np.asarray(position, dtype=float))
    runs = y.shape[0]
    nan = np.full(runs, np.nan)
    overshoot, rise, rise_start, settle2, settle5, sse, swings = [], [], [], [], [], [], []
    settled = np.ones(runs, dtype=bool)
    growing = np.zeros(runs, dtype=bool)
    steps = find_steps(r, step_threshold)
    for seg in steps:
        amp = seg.after - seg.before
        ts = t[seg.start:seg.stop] - t[seg.start]
        e = (y[:, seg.start:seg.stop] - seg.before) / amp
        overshoot.append(np.maximum(e.max(axis=1) - 1.0, 0.0))
        i10, i90 = _first_index(e >= 0.1), _first_index(e >= 0.9)
        rose = (i10 >= 0) & (i90 >= 0)
        rise.append(np.where(rose, ts[i90] - ts[np.maximum(i10, 0)], np.nan))
        rise_start.append(np.where(rose, ts[np.maximum(i10, 0)], np.nan))
        for band, out in ((0.02, settle2), (0.05, settle5)):
            outside = np.abs(e - 1.0) > band
            # last index outside the band; settled only if the final sample is inside
            last_out = outside.shape[1] - 1 - _first_index(outside[:, ::-1])
            ok = ~outside[:, -1]
            value = np.where(last_out >= outside.shape[1], 0.0,
                             ts[np.minimum(last_out + 1, len(ts) - 1)])
            out.append(np.where(ok, value, np.nan))
            if band == 0.05:
                settled &= ok
        swings.append(oscillations(e))
        tail = max(1, (seg.stop - seg.start) // 10)
        sse.append((y[:, seg.stop - tail:seg.stop] - seg.after).mean(axis=1))
        n = e.shape[1]
        if n >= 4:
            early = np.abs(e[:, n // 4:n // 2] - 1.0).max(axis=1)
            late = np.abs(e[:, 3 * n // 4:] - 1.0).max(axis=1)
            growing |= (late > 0.05) & (late >= UNDAMPED_RATIO * early)
    dt = np.diff(t, append=t[-1] if len(t) < 2 else 2 * t[-1] - t[-2])
    iae = (np.abs(r[None, :] - y) * dt[None, :]).sum(axis=1)

    def worst(values: list[np.ndarray], how: str) -> np.ndarray:
        if not values:
            return nan
        stack = np.vstack(values)
        if how == "mean":
            with warnings.catch_warnings():  # runs with no value at all stay NaN, quietly
                warnings.simplefilter("ignore", RuntimeWarning)
                return np.nanmean(stack, axis=0)
        if how == "absmax":
            return stack[np.nanargmax(np.abs(stack), axis=0), np.arange(runs)]
        # max, but NaN (never settled) wins: a run that does not settle has no settling time
        return np.where(np.isnan(stack).any(axis=0), np.nan,
                        np.max(np.where(np.isnan(stack), -np.inf, stack), axis=0))

    out: dict[str, Any] = {
        "overshoot": worst(overshoot, "max"),
        "rise_time_s": worst(rise, "mean"),
        "settling_time_2_s": worst(settle2, "max"),
        "settling_time_5_s": worst(settle5, "max"),
        "steady_state_error_m": worst(sse, "absmax"),
        "iae": iae,
    }
    if command is not None:
        u = np.atleast_2d(np.asarray(command, dtype=float))
        out["u_peak"] = np.abs(u).max(axis=1)
        out["u_rms"] = np.sqrt((u**2).mean(axis=1))
    out["unstable"] = ~settled
    out["undamped"] = growing
    out["steps"] = len(steps)
    out["oscillations"] = np.vstack(swings).max(axis=0) if swings else np.zeros(runs, np.int64)
    per_step = [{"start_s": float(t[seg.start]), "before_m": seg.before, "after_m": seg.after,
                 "overshoot": overshoot[k], "rise_time_s": rise[k], "rise_start_s": rise_start[k],
                 "settling_time_2_s": settle2[k], "settling_time_5_s": settle5[k],
                 "steady_state_error_m": sse[k], "oscillations": swings[k]}
                for k, seg in enumerate(steps)]
    if np.ndim(position) == 1:
        out = {k: (v if k == "steps" else scalar(v[0])) for k, v in out.items()}
        per_step = [{k: (v if isinstance(v, float) else scalar(v[0])) for k, v in step.items()}
                    for step in per_step]
    out["per_step"] = per_step
    return out


def scalar(value: Any) -> Any:
    """A numpy value as JSON wants it: bool, int, float, or None for NaN."""
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer | int):
        return int(value)
    f = float(value)
    return None if math.isnan(f) else f


def distribution(values: np.ndarray) -> dict[str, float | None]:
    """{mean, p50, p95, max} of per-run values, ignoring NaN (runs with no value)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "p50": None, "p95": None, "max": None}
    return {"mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max())}
