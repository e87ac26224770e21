"""Figures in the style of a control paper (matplotlib, Agg: files only, no screen needed).

The response, RTT and lateness figures of a session, in the one look of `hil.core.figures`.

The figure builders return the `Figure` (tests inspect its artists); `plot_response` and the
callers in `hil.analysis.replay`, `hil.commands.sim` and `hil.design.plots` save them. Artists a
reader (or a
test) looks for carry a gid: "band-2pct" (the ±2 % band around a step's target), "rise" and
"settle" (where `hil.sim.metrics` measured the rise and the 2 % settling), "mean" and "p99" (RTT
statistics), "ks" (where the empirical and fitted CDFs are furthest apart), "period" (the
plant's tick period on the lateness histogram).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from hil.core.figures import COLOR, bin_edges, place_legend, save, styled  # noqa: E402

__all__ = ["U_LABEL", "controller_line", "lateness_figure", "plot_response", "response_figure",
           "rtt_figure"]

U_LABEL = "valve opening u (normalised, -1..1)"
BAND = 0.02  # the settling band of `hil.sim.metrics` (settling_time_2_s, oscillations)


# ---- labels ----------------------------------------------------------------------------------

def controller_line(design: Mapping[str, Any] | None) -> str:
    """The gains and the set-point structure for a title: kp, ki, kd, b and F_sp."""
    if not design:
        return "controller configuration unknown"
    fsp = "off"
    if design.get("setpoint_filter", True) and float(design.get("tau_sp") or 0.0) > 0:
        fsp = f"τ_sp = {float(design['tau_sp']):.3g} s"
    return (f"kp = {float(design['kp']):.4g}, ki = {float(design['ki']):.4g}, "
            f"kd = {float(design['kd']):.4g}, b = {float(design.get('b', 1.0)):.3g}, F_sp {fsp}")


def _fmt_s(value: float | None, digits: int = 3) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.{digits}g}"


# ---- the response (paper Figs. 8-10) ---------------------------------------------------------

def _segments(steps: Sequence[Mapping[str, Any]], t_end: float) -> list[tuple[float, float]]:
    """(start, end) of each step's segment: until the next step, the last until the record's
    end."""
    starts = [float(s["start_s"]) for s in steps]
    return list(zip(starts, [*starts[1:], t_end][:len(starts)], strict=True))


def _band(ax: Axes, steps: Sequence[Mapping[str, Any]], spans: list[tuple[float, float]],
          *, centre: str = "target", scale: float = 1.0) -> None:
    """The ±2 % band of each step: around its target (position) or around 0 (error)."""
    for st, (a, b) in zip(steps, spans, strict=True):
        half = BAND * abs(float(st["after_m"]) - float(st["before_m"]))
        mid = float(st["after_m"]) if centre == "target" else 0.0
        ax.fill_between([a, b], (mid - half) * scale, (mid + half) * scale, color=COLOR["band"],
                        alpha=0.25, lw=0, gid="band-2pct")


def _marks(ax: Axes, steps: Sequence[Mapping[str, Any]]) -> None:
    """Where each step crossed 10 % and 90 % of its size (rise) and settled into ±2 %."""
    rise_t, rise_y, settle_t, settle_y = [], [], [], []
    for st in steps:
        t0, lo, hi = float(st["start_s"]), float(st["before_m"]), float(st["after_m"])
        t10, tr, ts = st.get("rise_start_s"), st.get("rise_time_s"), st.get("settling_time_2_s")
        if t10 is not None and tr is not None and np.isfinite(t10) and np.isfinite(tr):
            rise_t += [t0 + t10, t0 + t10 + tr]
            rise_y += [lo + 0.1 * (hi - lo), lo + 0.9 * (hi - lo)]
        if ts is not None and np.isfinite(ts):
            settle_t.append(t0 + ts)
            settle_y.append(hi)
    ax.plot(rise_t, rise_y, "^", color=COLOR["mark"], ms=4, ls="none", gid="rise",
            label="10 % / 90 % (rise)")
    ax.plot(settle_t, settle_y, "D", color=COLOR["mark"], ms=4, ls="none", gid="settle",
            label="settled in ±2 %")


def _zoom_step(steps: Sequence[Mapping[str, Any]]) -> int:
    """The step to zoom on: the most swings through the target, then the largest overshoot."""
    return max(range(len(steps)), key=lambda k: (int(steps[k].get("oscillations") or 0),
                                                 float(steps[k].get("overshoot") or 0.0), -k))


def _zoom(ax: Axes, k: int, steps: Sequence[Mapping[str, Any]], span: tuple[float, float],
          curves: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]]) -> None:
    st = steps[k]
    a, b = span
    lo, hi = float(st["before_m"]), float(st["after_m"])
    amp, sign = abs(hi - lo), float(np.sign(hi - lo)) or 1.0
    for x, y, style in curves:
        sel = (x >= a - 0.3) & (x <= b)
        ax.plot(x[sel], y[sel], **style)
    ax.fill_between([a, b], hi - BAND * amp, hi + BAND * amp, color=COLOR["band"], alpha=0.25,
                    lw=0, gid="band-2pct")
    over = float(st.get("overshoot") or 0.0)
    # around the target: the last quarter of the approach, the overshoot and the band
    lim = sorted((hi - sign * 0.3 * amp, hi + sign * max(1.6 * over, 0.06) * amp))
    ax.set_ylim(*lim)
    ax.set_xlim(a - 0.3, b)
    t10, tr, ts = st.get("rise_start_s"), st.get("rise_time_s"), st.get("settling_time_2_s")
    # the numbers go in the title, where they cover no curve
    rise = settle = ""
    if t10 is not None and tr is not None:
        ax.axvspan(a + t10, a + t10 + tr, color="0.5", alpha=0.15, lw=0, gid="rise")
        rise = f"; rise {tr:.2f} s (shaded)"
    if ts is not None:
        ax.axvline(a + ts, color=COLOR["mark"], ls="--", lw=1, gid="settle")
        settle = f"settled into ±2 % {ts:.2f} s after the step (dashed)"
    else:
        settle = "never inside ±2 % before the next step"
    swings = int(st.get("oscillations") or 0)
    ax.set_title(f"zoom: step {k + 1}, {lo * 1e3:.0f} → {hi * 1e3:.0f} mm at {a:.2f} s\n"
                 f"overshoot {100 * over:.2g} %, {swings} swing{'' if swings == 1 else 's'}"
                 f"{rise}\n{settle}", fontsize=8.5)
    ax.set_ylabel("position (m)")
    ax.set_xlabel("time from first step (s)")


def _step_table(ax: Axes, steps: Sequence[Mapping[str, Any]], rows: int = 10) -> None:
    ax.axis("off")
    if not steps:
        ax.text(0, 1, "no complete step in the record", va="top", transform=ax.transAxes)
        return
    cells = [[f"{k + 1}", f"{float(st['start_s']):.2f}",
              f"{100 * float(st.get('overshoot') or 0.0):.2f}",
              _fmt_s(st.get("rise_time_s")), _fmt_s(st.get("settling_time_2_s")),
              f"{int(st.get('oscillations') or 0)}"]
             for k, st in enumerate(steps[:rows])]
    if len(steps) > rows:
        cells.append(["…", f"{len(steps) - rows} more", "", "", "", ""])
    header = ["step", "at\n(s)", "overshoot\n(%)", "rise\n(s)", "settling\n2 % (s)", "swings"]
    height = 0.085 * (len(cells) + 2)  # the header row is two lines
    table = ax.table(cellText=cells, colLabels=header, cellLoc="center", colLoc="center",
                     colWidths=[0.1, 0.14, 0.2, 0.16, 0.22, 0.18],
                     bbox=(0.0, 1.0 - height, 1.0, height))
    table.auto_set_font_size(False)
    table.set_fontsize(7.5)
    for (row, _), cell in table.get_celld().items():
        cell.set_height(cell.get_height() * (2 if row == 0 else 1))
        cell.set_linewidth(0.5)
    ax.set_title("per step (hil.sim.metrics)", fontsize=9)


@styled
def response_figure(t: np.ndarray, reference: np.ndarray, position: np.ndarray, *,
                    steps: Sequence[Mapping[str, Any]] = (),
                    filtered_t: np.ndarray | None = None,
                    filtered_reference: np.ndarray | None = None,
                    u_t: np.ndarray | None = None, u: np.ndarray | None = None,
                    rtt_t: np.ndarray | None = None, rtt_s: np.ndarray | None = None,
                    tau_max_s: float | None = None, title: str = "") -> Figure:
    """Paper Figs. 8–10 as a control engineer reads them, every time in seconds from the first
    reference step: left, sharing that axis, the reference, F_sp·reference (when given) and the
    position with each step's ±2 % band and its rise and settling marked (`steps`: the
    per-step metrics of `hil.sim.metrics.tracking_metrics`, never recomputed here), the error
    x_ref − x, the valve opening u and the RTT; right, a zoom on one step, the legend and the
    numbers per step.

    Parameters
    ----------
    t, reference, position : arrays
        The plant's samples (s from the first step, m, m).
    filtered_t, filtered_reference : arrays, optional
        F_sp(x_ref) at the controller's periods; leave out when the session had no F_sp.
    u_t, u : arrays, optional
        The valve command at the controller's periods (-1..1).
    rtt_t, rtt_s : arrays, optional
        Each round trip the plant measured, at the time it measured it (s, s).
    tau_max_s : float, optional
        A bound to draw on the RTT panel (the paper's τ_max, above which it expects trouble).
    """
    t = np.asarray(t, dtype=float)
    fig = plt.figure(figsize=(13, 9.2))
    grid = fig.add_gridspec(4, 2, width_ratios=[2.5, 1], height_ratios=[2.6, 1.1, 1.1, 1.1],
                            left=0.065, right=0.985, top=0.87, bottom=0.06, wspace=0.2,
                            hspace=0.12)
    pos = fig.add_subplot(grid[0, 0])
    err = fig.add_subplot(grid[1, 0], sharex=pos)
    valve = fig.add_subplot(grid[2, 0], sharex=pos)
    rtt_ax = fig.add_subplot(grid[3, 0], sharex=pos)
    zoom = fig.add_subplot(grid[0, 1])
    legend_ax = fig.add_subplot(grid[1, 1])
    table_ax = fig.add_subplot(grid[2:, 1])
    t_end = float(t[-1]) if t.size else 0.0
    spans = _segments(steps, t_end)

    curves: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]] = [
        (t, np.asarray(reference, dtype=float),
         {"color": COLOR["reference"], "ls": "--", "lw": 1.0, "label": r"reference $x_{ref}$"})]
    if filtered_t is not None and filtered_reference is not None:
        curves.append((np.asarray(filtered_t, dtype=float),
                       np.asarray(filtered_reference, dtype=float),
                       {"color": COLOR["filtered"], "lw": 1.0,
                        "label": r"$F_{sp}\,x_{ref}$ (filtered)"}))
    curves.append((t, np.asarray(position, dtype=float),
                   {"color": COLOR["position"], "lw": 1.3, "label": "position $x$"}))
    _band(pos, steps, spans)
    for x, y, style in curves:
        pos.plot(x, y, **style)
    _marks(pos, steps)
    pos.set_ylabel("position (m)")
    pos.tick_params(labelbottom=False)

    e_mm = (np.asarray(reference, dtype=float) - np.asarray(position, dtype=float)) * 1e3
    _band(err, steps, spans, centre="zero", scale=1e3)
    err.plot(t, e_mm, color=COLOR["error"], lw=1.0, label=r"error $x_{ref} - x$")
    # linear inside a few bands, logarithmic beyond: the ±2 % band and the step's jump both show
    amps = [abs(float(s["after_m"]) - float(s["before_m"])) for s in steps]
    band_mm = BAND * max(amps, default=0.1) * 1e3
    err.set_yscale("symlog", linthresh=2.5 * band_mm, linscale=1.5)
    reach = max(float(np.nanmax(np.abs(e_mm), initial=0.0)), 3 * band_mm)
    ticks = [band_mm, *(10.0 ** np.arange(np.ceil(np.log10(2.5 * band_mm)),
                                          np.log10(reach) + 1e-9))]
    err.set_yticks([-v for v in ticks[::-1]] + [0.0] + ticks)
    err.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(
        lambda v, _: f"{v:g}".replace("-", "\N{MINUS SIGN}")))
    err.yaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    err.set_ylabel("error $x_{ref} - x$ (mm)")
    err.tick_params(labelbottom=False)

    if u_t is not None and u is not None:
        valve.step(u_t, u, where="post", color=COLOR["u"], lw=1.0, label="valve opening $u$")
    valve.set_ylim(-1.08, 1.08)
    valve.set_yticks([-1, -0.5, 0, 0.5, 1])
    valve.set_ylabel(U_LABEL.replace(" (", "\n("))
    valve.tick_params(labelbottom=False)

    if rtt_t is not None and rtt_s is not None and len(rtt_s):
        rtt_ax.plot(rtt_t, np.asarray(rtt_s, dtype=float) * 1e3, ".", color=COLOR["rtt"], ms=2,
                    label="RTT per command")
    if tau_max_s is not None:
        rtt_ax.axhline(tau_max_s * 1e3, color="k", ls=":", lw=1,
                       label=f"τ_max = {tau_max_s * 1e3:.0f} ms (paper)")
    rtt_ax.set_ylim(bottom=0)
    rtt_ax.set_ylabel("RTT (ms)")
    rtt_ax.set_xlabel("time from first step (s)")
    if t.size:
        pos.set_xlim(float(t[0]), t_end)

    if steps:
        k = _zoom_step(steps)
        _zoom(zoom, k, steps, spans[k], curves)
    else:
        zoom.axis("off")
    _step_table(table_ax, steps)

    handles = [h for ax in (pos, err, valve, rtt_ax) for h in ax.get_legend_handles_labels()[0]]
    handles.insert(1 if filtered_t is None else 2, Patch(color=COLOR["band"], alpha=0.25,
                                                         label="±2 % band"))
    legend_ax.axis("off")
    legend_ax.legend(handles=handles, loc="center", ncol=2, frameon=False)
    if title:
        fig.suptitle(title)
    fig.align_ylabels([pos, err, valve, rtt_ax])
    return fig


def plot_response(path: str | Path, t: np.ndarray, reference: np.ndarray, position: np.ndarray,
                  **kwargs: Any) -> Path:
    """`response_figure` written to `path`."""
    return save(response_figure(t, reference, position, **kwargs), path)


# ---- the RTT distribution (paper Fig. 4) -----------------------------------------------------

def _ecdf_against(x: np.ndarray, fit: Any) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The empirical CDF the fit's KS statistic was taken on (`hil.design.rtt`): of the samples
    above loc when exact, at the bin tops when quantised; and where it is furthest from the
    fitted CDF (at x, by how much: empirical − fitted)."""
    if fit.quantum > 0:
        steps = np.round(x / fit.quantum).astype(np.int64)
        values, counts = np.unique(steps, return_counts=True)
        xs = values * fit.quantum + fit.quantum / 2
        ecdf = np.cumsum(counts) / x.size
        gaps = ecdf - fit.cdf(xs)
        i = int(np.argmax(np.abs(gaps)))
        return xs, ecdf, float(xs[i]), float(gaps[i])
    xs = np.sort(x[x > fit.loc])
    n = xs.size
    model = fit.cdf(xs)
    above, below = np.arange(1, n + 1) / n - model, model - np.arange(n) / n
    i_a, i_b = int(np.argmax(above)), int(np.argmax(below))
    if above[i_a] >= below[i_b]:
        return xs, np.arange(1, n + 1) / n, float(xs[i_a]), float(above[i_a])
    # just below xs[i_b] the empirical CDF is still i_b / n
    return xs, np.arange(1, n + 1) / n, float(xs[i_b]), -float(below[i_b])


@styled
def rtt_figure(rtt_s: np.ndarray, fit: Any = None, *, quantum: float = 0.0,
               title: str = "RTT distribution (paper Fig. 4)") -> Figure:
    """Left: the histogram of the recorded RTTs (density; `bin_edges`) with the fitted shifted
    gamma's density, the mean and the 99th percentile; right: the empirical CDF against the
    fitted CDF, which is what the Kolmogorov–Smirnov statistic measures, its largest gap
    marked. `quantum`: the samples' resolution for the bins when the fit treats them as exact
    (the plant's tick)."""
    x = np.asarray(rtt_s, dtype=float)
    x = x[np.isfinite(x)]
    fig, (hist, cdf) = plt.subplots(1, 2, figsize=(12, 4.6), width_ratios=[1.25, 1])
    ms = 1e3
    edges = bin_edges(x, fit.quantum if fit is not None and fit.quantum > 0 else quantum)
    heights, _, _ = hist.hist(x * ms, bins=edges * ms, density=bool(x.size), color=COLOR["data"],
                              alpha=0.55, label=f"recorded RTT ({x.size} samples, "
                                                f"{(edges[1] - edges[0]) * ms:.3g} ms bins)")
    # headroom above the bars (and the marker lines end below it) for the legend
    headroom = 0.66
    top = float(edges[-1])
    if fit is not None:
        grid = np.linspace(max(0.0, fit.loc - 0.002), top, 800)
        # density per ms: the histogram is in ms
        hist.plot(grid * ms, fit.pdf(grid) / ms, color=COLOR["fit"], lw=1.5,
                  label=f"fitted shifted gamma: shape {fit.shape:.3g}, scale "
                        f"{fit.scale * ms:.3g} ms, loc {fit.loc * ms:.3g} ms")
    if x.size:
        mean, p99 = float(x.mean()), float(np.percentile(x, 99))
        hist.axvline(mean * ms, ymax=headroom, color="k", ls="--", lw=1, gid="mean",
                     label=f"mean {mean * ms:.1f} ms")
        hist.axvline(p99 * ms, ymax=headroom, color="k", ls=":", lw=1.2, gid="p99",
                     label=f"p99 {p99 * ms:.1f} ms")
    hist.set_ylim(0, float(np.max(heights, initial=1e-3)) / (headroom - 0.02))
    hist.set_xlim(max(0.0, float(edges[0]) - 0.002) * ms, top * ms)
    hist.set_xlabel("RTT (ms)")
    hist.set_ylabel("probability density (1/ms)")
    hist.set_title(title)

    if fit is not None and x.size:
        xs, ecdf, at, gap = _ecdf_against(x, fit)
        cdf.step(xs * ms, ecdf, where="post", color=COLOR["data"], lw=1.3,
                 label="empirical CDF" + (" (above loc)" if fit.quantum == 0 else
                                          f" (at {fit.quantum * ms:g} ms steps)"))
        grid = np.linspace(max(0.0, fit.loc - 0.002), top, 800)
        cdf.plot(grid * ms, fit.cdf(grid), color=COLOR["fit"], lw=1.3,
                 label=f"fitted CDF (KS D = {fit.ks_statistic:.3f}, p = {fit.ks_pvalue:.2g})")
        model = float(fit.cdf(at))
        cdf.plot([at * ms, at * ms], sorted((model, model + gap)), color="k", lw=2.5, gid="ks",
                 label=f"largest gap {abs(gap):.3f} at {at * ms:.1f} ms")
    elif x.size:
        xs = np.sort(x)
        cdf.step(xs * ms, np.arange(1, xs.size + 1) / xs.size, where="post",
                 color=COLOR["data"], lw=1.3, label="empirical CDF")
    cdf.set_xlim(hist.get_xlim())
    cdf.set_ylim(0, 1.02)
    cdf.set_xlabel("RTT (ms)")
    cdf.set_ylabel("cumulative probability (-)")
    cdf.set_title("empirical against fitted CDF (what KS measures)")
    fig.tight_layout()
    place_legend(hist)
    place_legend(cdf)
    return fig


# ---- the plant's tick lateness ---------------------------------------------------------------

@styled
def lateness_figure(lateness_us: np.ndarray, *, period_us: float = 500.0,
                    overruns: int | None = None) -> Figure:
    """Histogram of how late each plant tick started (log counts), with the tick period
    (a tick later than it overlaps the next) and the 99th percentile marked."""
    lat = np.asarray(lateness_us, dtype=float)
    lat = lat[np.isfinite(lat)]
    fig, ax = plt.subplots(figsize=(8, 4.6))
    hi = max(float(lat.max(initial=0.0)), 1.2 * period_us)
    ax.hist(lat, bins=np.linspace(min(0.0, float(lat.min(initial=0.0))), hi, 201),
            color=COLOR["rtt"], alpha=0.8, log=bool(lat.size), label=f"{lat.size} ticks")
    ax.axvline(period_us, color="tab:red", lw=1.5, gid="period",
               label=f"tick period {period_us:g} µs")
    if lat.size:
        p99 = float(np.percentile(lat, 99))
        ax.axvline(p99, color="k", ls="--", lw=1, gid="p99", label=f"p99 {p99:.1f} µs")
        late = int(np.count_nonzero(lat > period_us))
        ax.text(period_us, 0.97, f"  {late} ticks ({100 * late / lat.size:.2g} %) later than "
                f"a period", transform=ax.get_xaxis_transform(), va="top", fontsize=8,
                color="tab:red")
    ax.set_xlabel("tick lateness (µs)")
    ax.set_ylabel("ticks (count)")
    extra = "" if overruns is None else f", {overruns} overruns"
    ax.set_title(f"plant tick lateness ({lat.size} ticks{extra})")
    ax.set_xlim(left=min(0.0, float(lat.min(initial=0.0))))
    fig.tight_layout()
    place_legend(ax)
    return fig
