"""What a campaign found: per-cell statistics, the theory beside them, and the plot.

Per cell: the fraction of runs that did not settle (`hil sim`'s `unstable`: a step that never
enters the 5 % band), and the 50th and 95th percentiles of overshoot, 5 % settling time and
IAE over its runs.

The theory the empirical boundary is drawn against, for a gain axis (a plant parameter the
linearised gain is proportional to, `plant.flow_coefficient` as a factor, or `linear.k`) and
a delay axis of constant round trips (`const:` specs):

- the exact delay margin of the linearised loop L = g·C·F_n·P at each gain factor g
  (`hil.design.margins.delay_margin`: the largest total loop delay it stays stable for);
- the region the design's W_U test claims (the gain range and the delay range its weight
  covers), with its verdict (‖W_U T‖∞ < 1 or not).

The sampled loop adds to the round trip what continuous-time theory does not see: the wait
for the controller's next period and the zero-order hold of its command, about one period
(10 ms) on average, and the plant's tick. docs/design.md states where the two meet.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.run import COLUMNS_METRICS, axis_number, cells
from hil.campaign.spec import Axis, CampaignSpec

GAIN_AXES = ("plant.flow_coefficient", "linear.k")


def summary(spec: CampaignSpec, table: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """One entry per cell: its axis values, runs, unstable fraction and percentiles."""
    out = []
    for cell in cells(spec):
        sel = table["cell"] == cell.index
        if not sel.any():
            continue
        row: dict[str, Any] = {"cell": cell.index, **{k: _plain(v) for k, v in
                                                      cell.values.items()},
                               "runs": int(sel.sum()),
                               "unstable_fraction": float(np.mean(table["unstable"][sel])),
                               "undamped_fraction": float(np.mean(table["undamped"][sel]))}
        for m in ("overshoot", "settling_time_5_s", "iae"):
            v = np.asarray(table[m][sel], dtype=float)
            v = v[np.isfinite(v)]
            row[m] = {"p50": float(np.percentile(v, 50)) if v.size else None,
                      "p95": float(np.percentile(v, 95)) if v.size else None}
        out.append(row)
    return out


def _plain(v: Any) -> Any:
    return v.item() if hasattr(v, "item") else v


def theory(spec: CampaignSpec, gains: np.ndarray) -> dict[str, Any]:
    """The linear theory of the campaign's nominal design, on a grid of gain factors."""
    from hil.design.loop import Loop
    from hil.design.margins import delay_margin
    from hil.design.plant import DelayedPlant
    from hil.design.run import run_design

    ms = [a for a in spec.axes if a.name == "controller.ms"]
    result = run_design(ms=float(ms[0].values[0])) if ms else run_design()
    # The loop without its delay: the delay margin is then the total loop delay it stands.
    loop = Loop(DelayedPlant(result.plant.num, result.plant.den, 0.0), result.pid.kp,
                result.pid.ki, result.pid.kd, filter_omega0=result.twodof.omega0,
                filter_n=result.twodof.n)
    w = loop.grid()
    margins = [float(delay_margin(loop.with_gain(float(g)), w)) for g in gains]
    check = result.robust.primary
    return {"gain": [float(g) for g in gains], "delay_margin_s": margins,
            "wu": {"gain_range": list(check.gain_range),
                   "delay_range_s": [result.tau_nom + check.theta_range[0],
                                     result.tau_nom + check.theta_range[1]],
                   "peak_wu_t": check.peak_wu_t, "holds": check.holds},
            "exact": {"delay_margin_nominal_s": result.margins.delay_margin_s,
                      "delay_margin_worst_gain_s": result.margins.delay_margin_worst_gain_s,
                      "worst_gain": result.margins.worst_gain,
                      "holds_to_tau_max": result.robust.exact_holds,
                      "tau_max_s": result.tau_max}}


def boundary_axes(spec: CampaignSpec, x: str | None, y: str | None) -> tuple[Axis, Axis]:
    """The two axes of the plot: given, or the gain and the delay axis when there are."""
    by = {a.name: a for a in spec.axes}
    if x is None or y is None:
        gain = next((a for a in spec.axes if a.name in GAIN_AXES), None)
        delay = next((a for a in spec.axes if a.kind == "delay" and a.numeric), None)
        numeric = [a for a in spec.axes if _numeric(a)]
        x = x or (gain.name if gain else numeric[0].name if numeric else None)
        y = y or (delay.name if delay else next((a.name for a in numeric if a.name != x),
                                                None))
    for name in (x, y):
        if name not in by:
            raise ValueError(f"plot axis {name!r} is not an axis of the campaign "
                             f"({', '.join(by)})")
        if not _numeric(by[name]):
            raise ValueError(f"plot axis {name!r} has no numbers to draw on an axis")
    return by[x], by[y]  # type: ignore[index]


def _numeric(a: Axis) -> bool:
    return bool(a.values) and all(axis_number(a, v) is not None for v in a.values)


def plot(spec: CampaignSpec, table: dict[str, np.ndarray], path: Path, *,
         x: str | None = None, y: str | None = None,
         theory_data: dict[str, Any] | None = None) -> Path:
    """The empirical stability boundary over two axes (the unstable fraction of each cell,
    averaged over the other axes), with the theory drawn on top where it applies."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ax_x, ax_y = boundary_axes(spec, x, y)
    xs = sorted({axis_number(ax_x, v) for v in ax_x.values})
    ys = sorted({axis_number(ax_y, v) for v in ax_y.values})
    grid = np.full((len(ys), len(xs)), np.nan)
    col_x = np.array([axis_number(ax_x, v) for v in table[ax_x.name]])
    col_y = np.array([axis_number(ax_y, v) for v in table[ax_y.name]])
    for j, yv in enumerate(ys):
        for i, xv in enumerate(xs):
            sel = (col_x == xv) & (col_y == yv)
            if sel.any():
                grid[j, i] = float(np.mean(table["unstable"][sel]))
    undamped = np.full((len(ys), len(xs)), np.nan)
    for j, yv in enumerate(ys):
        for i, xv in enumerate(xs):
            sel = (col_x == xv) & (col_y == yv)
            if sel.any():
                undamped[j, i] = float(np.mean(table["undamped"][sel]))
    fig, ax = plt.subplots(figsize=(7.5, 5.2), constrained_layout=True)
    mesh = ax.pcolormesh(_edges(xs), _edges(ys), grid, cmap="Reds", vmin=0, vmax=1,
                         shading="flat")
    fig.colorbar(mesh, ax=ax, label="fraction of runs that do not settle (5 % band)")
    # The empirical stability boundary: in each column, the lower edge of the first cell where
    # most runs diverge.
    ex, ey = _edges(xs), _edges(ys)
    bx, by = [], []
    for i in range(len(xs)):
        rows = np.flatnonzero(undamped[:, i] > 0.5)
        if rows.size:
            bx += [ex[i], ex[i + 1]]
            by += [ey[rows[0]], ey[rows[0]]]
    if bx:
        ax.plot(bx, by, color="tab:purple", lw=2, drawstyle="steps-post",
                label="the loop does not damp out above (most runs)")
    gain_axis = ax_x.name in GAIN_AXES
    if theory_data is not None and gain_axis and ax_y.kind == "delay":
        g = np.asarray(theory_data["gain"])
        ax.plot(g, theory_data["delay_margin_s"], color="k", lw=2,
                label="exact delay margin of the linear loop")
        wu = theory_data["wu"]
        (g0, g1), (d0, d1) = wu["gain_range"], wu["delay_range_s"]
        verdict = "holds" if wu["holds"] else "fails"
        ax.add_patch(plt.Rectangle((g0, d0), g1 - g0, d1 - d0, fill=False, ls="--",
                                   color="tab:blue", lw=1.5,
                                   label=f"W_U test's region (‖W_U T‖∞ = "
                                         f"{wu['peak_wu_t']:.2f}: {verdict})"))
        ax.set_ylim(min(ys[0], 0.0), max(ys[-1], max(theory_data["delay_margin_s"])) * 1.05)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax.set_xlabel(_label(ax_x))
    ax.set_ylabel(_label(ax_y))
    ax.set_title(f"{spec.name}: {spec.runs} run(s) per cell, {spec.duration_s:g} s each")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _edges(v: list[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if len(a) == 1:
        return np.array([a[0] - 0.5, a[0] + 0.5])
    mid = (a[1:] + a[:-1]) / 2
    return np.concatenate([[a[0] - (mid[0] - a[0])], mid, [a[-1] + (a[-1] - mid[-1])]])


def _label(a: Axis) -> str:
    if a.name == "plant.flow_coefficient" and a.scale:
        return "plant gain k / k_nom (valve flow coefficient factor)"
    if a.name == "linear.k":
        return "plant gain k / k_nom"
    if a.kind == "delay":
        return "round-trip delay (s)" if a.numeric else "delay model"
    return a.name + (" (× default)" if a.scale else "")


def boundary(spec: CampaignSpec, table: dict[str, np.ndarray], gain: Axis,
             delay: Axis) -> list[dict[str, float | None]]:
    """Per gain value: the smallest delay whose cell has a majority of unsettled runs, and the
    smallest with a majority of undamped ones."""
    out = []
    col_g = np.array([axis_number(gain, v) for v in table[gain.name]])
    col_d = np.array([axis_number(delay, v) for v in table[delay.name]])
    for g in sorted(set(col_g.tolist())):
        row: dict[str, float | None] = {"gain": g}
        for key, metric in (("first_unsettled_delay_s", "unstable"),
                            ("first_undamped_delay_s", "undamped")):
            row[key] = None
            for d in sorted(set(col_d.tolist())):
                sel = (col_g == g) & (col_d == d)
                if sel.any() and np.mean(table[metric][sel]) > 0.5:
                    row[key] = d
                    break
        out.append(row)
    return out


__all__ = ["COLUMNS_METRICS", "boundary", "plot", "summary", "theory"]
