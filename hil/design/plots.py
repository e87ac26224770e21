"""The figures of a design, as PNG files (matplotlib, Agg backend, the style of
`hil.analysis.plots`).

`figures(result)` builds them (tests inspect their artists), `write_plots` saves them.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from hil.core.errors import ConfigError  # noqa: E402
from hil.core.figures import COLOR, bin_edges, place_legend, save, styled  # noqa: E402
from hil.design.loop import Loop  # noqa: E402
from hil.design.plant import DelayedPlant  # noqa: E402
from hil.design.result import DesignResult  # noqa: E402
from hil.design.robust import theta_range, uncertainty_bound  # noqa: E402
from hil.design.twodof import MAX_OVERSHOOT  # noqa: E402


def _loop(result: DesignResult) -> Loop:
    plant = DelayedPlant(result.plant.num, result.plant.den, result.plant.delay)
    return Loop(plant=plant, kp=result.pid.kp, ki=result.pid.ki, kd=result.pid.kd,
                derivative_tf=result.pid.tf)


def figures(result: DesignResult) -> dict[str, Figure]:
    """nyquist.png, robust.png, rtt.png and step.png of the design, as Figures."""
    loop = _loop(result)
    return {"nyquist.png": nyquist_figure(result, loop), "robust.png": robust_figure(result, loop),
            "rtt.png": rtt_figure(result), "step.png": step_figure(result)}


def write_plots(result: DesignResult, directory: str | Path) -> list[Path]:
    """Write nyquist.png, robust.png, rtt.png and step.png into `directory`; returns the paths."""
    out = Path(directory)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create plot directory {out}: {exc}") from None
    return [save(fig, out / name) for name, fig in figures(result).items()]


def _label_points(ax: plt.Axes, points: list[tuple[str, complex]],
                  anchors: list[tuple[float, float]]) -> None:
    """Label touching points from text stacked at free places (axes fractions) with arrows, so
    points close together get labels that do not overlap."""
    order = sorted(range(len(points)), key=lambda i: -points[i][1].imag)
    for slot, i in enumerate(order):
        text, pt = points[i]
        ax.annotate(text, (pt.real, pt.imag), xytext=anchors[slot % len(anchors)],
                    textcoords="axes fraction", fontsize=8, gid="tangency-label",
                    arrowprops={"arrowstyle": "->", "lw": 0.7, "color": "0.3"},
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.7", "lw": 0.5})


@styled
def nyquist_figure(result: DesignResult, loop: Loop | None = None) -> Figure:
    """The loop L(jω) = C P_nom with the r = 1/Ms circle and the points P1..Pn where the ki
    maximisation touches it (paper Fig. 5), whole and zoomed near the origin."""
    loop = loop or _loop(result)
    w = loop.grid(1000)
    w = w[(w > 1e-1 * result.margins.crossover_rad_s)]
    lw = loop.response(w)
    r = 1.0 / result.pid.ms
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.4))
    th = np.linspace(0, 2 * np.pi, 400)
    touch = [(f"$P_{{{i}}}$: ω = {wt:.4g} rad/s", complex(loop.response(np.array([wt]))[0]))
             for i, wt in enumerate(result.pid.tangency_rad_s, start=1)]
    # Left: the whole picture; right: zoom on the touching points near the origin. The labels
    # sit where the curve and the circle leave room, stacked top to bottom like the points.
    views = (((-2.5, 1.0), (-2.0, 1.5), [(0.64, 0.44), (0.64, 0.36), (0.64, 0.28), (0.64, 0.2)]),
             ((-0.35, 0.1), (-0.45, 0.15), [(0.04, 0.9), (0.04, 0.75), (0.04, 0.45),
                                            (0.04, 0.3)]))
    for ax, (xl, yl, anchors) in zip(axes, views, strict=True):
        ax.plot(lw.real, lw.imag, color=COLOR["position"],
                label=r"$L(j\omega) = C(j\omega)\,P_{nom}(j\omega)$")
        ax.plot(-1 + r * np.cos(th), r * np.sin(th), "--", color=COLOR["fit"],
                label=f"$r = 1/M_s$ = {r:.3f} around $-1$")
        ax.plot([p.real for _, p in touch], [p.imag for _, p in touch], "ko", ms=5,
                label="touching points")
        _label_points(ax, touch, anchors)
        ax.plot([-1], [0], "+", color=COLOR["fit"], ms=10)
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_aspect("equal")
        ax.set_xlabel(r"Re $L(j\omega)$ (-)")
        ax.set_ylabel(r"Im $L(j\omega)$ (-)")
    axes[1].set_title("zoom near the origin")
    axes[0].set_title(f"Nyquist: kp = {result.pid.kp:.4g}, ki = {result.pid.ki:.4g}, "
                      f"kd = {result.pid.kd:.4g}, $M_s$ = {result.pid.ms:.3g}")
    fig.tight_layout()
    place_legend(axes[0])
    return fig


@styled
def robust_figure(result: DesignResult, loop: Loop | None = None) -> Figure:
    """The small-gain test of robust stability (paper eq. 19): |W_U T| below 1 at every
    frequency, with |T|, |W_U| and the exact bound ℓ(ω) it covers."""
    loop = loop or _loop(result)
    w = loop.grid(300)
    lw = loop.response(w)
    t = np.abs(lw / (1 + lw))
    rp = result.robust.primary
    wu = np.abs(rp.weight.response(w))
    bound = uncertainty_bound(w, rp.gain_range,
                              theta_range(rp.uncertainty_delay, result.tau_nom, result.rtt.loc,
                                          result.tau_max))
    fig, ax = plt.subplots(figsize=(8, 4.8))
    ax.loglog(w, t, color=COLOR["position"], label=r"$|T(j\omega)|$")
    ax.loglog(w, wu * t, color=COLOR["fit"], lw=1.6,
              label=rf"$|W_U(j\omega)\,T(j\omega)|$ ({rp.uncertainty_delay} delay), "
                    f"peak {rp.peak_wu_t:.3f}")
    ax.loglog(w, wu, ":", color=COLOR["u"], label=r"$|W_U(j\omega)|$")
    ax.loglog(w, bound, "--", color="0.4",
              label=r"$\ell(\omega) = \max_{k,\theta}\,|k\,e^{-j\omega\theta} - 1|$")
    ax.plot([rp.peak_frequency_rad_s], [rp.peak_wu_t], "o", color=COLOR["fit"], ms=5,
            gid="peak")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlim(w[0], w[-1])
    ax.set_ylim(1e-3, 10)
    ax.grid(True, which="both", alpha=0.25)
    ax.set_xlabel(r"angular frequency $\omega$ (rad/s)")
    ax.set_ylabel("magnitude (-)")
    ax.set_title(r"Robust stability: $\|W_U T\|_\infty < 1$ is sufficient "
                 f"(θ in [{rp.theta_range[0]:.3g}, {rp.theta_range[1]:.3g}] s, "
                 f"k in [{rp.gain_range[0]:.3g}, {rp.gain_range[1]:.3g}])")
    fig.tight_layout()
    place_legend(ax)
    return fig


@styled
def rtt_figure(result: DesignResult) -> Figure:
    """The RTT model the design assumed (paper Fig. 4): histogram of the samples it was fitted
    to (or of seeded draws from the model, quantised as the paper measured), the shifted
    gamma, τ_nom and τ_max."""
    g = result.rtt
    samples = result.plots.rtt_samples if result.plots else None
    fig, ax = plt.subplots(figsize=(8, 4.8))
    hi = max(g.ppf(0.9995), result.tau_max) * 1.1
    q = g.quantum if g.quantum > 0 else 0.01
    label = f"{0 if samples is None else len(samples)} samples"
    if samples is None or not len(samples):
        # No data: what the model predicts a 0.01 s-quantised measurement would look like.
        samples = np.round(g.rvs(5000, seed=0) / q) * q
        label = f"5000 seeded model draws, quantised to {q * 1e3:g} ms"
        edges = np.arange(np.min(samples) - q / 2, max(np.max(samples), hi) + q, q)
    else:
        edges = bin_edges(samples, g.quantum)
    ms = 1e3
    heights, _, _ = ax.hist(samples * ms, bins=edges * ms, density=True, alpha=0.55,
                            color=COLOR["data"], label=label)
    hi = max(hi, float(np.max(samples)) * 1.05)
    x = np.linspace(g.loc, hi, 600)
    ax.plot(x * ms, g.pdf(x) / ms, color=COLOR["fit"],
            label=f"shifted gamma: shape {g.shape:.3g}, scale {g.scale * ms:.3g} ms, "
                  f"loc {g.loc * ms:.3g} ms")
    headroom = 0.66  # the legend goes above the bars; the marker lines end below it
    ax.axvline(result.tau_nom * ms, ymax=headroom, color="k", ls="--", gid="mean",
               label=rf"$\tau_{{nom}}$ = mean = {result.tau_nom * ms:.4g} ms")
    ax.axvline(result.tau_max * ms, ymax=headroom, color="k", ls=":", lw=1.3, gid="tau-max",
               label=rf"$\tau_{{max}}$ = q{result.tau_max_quantile:g} = "
                     f"{result.tau_max * ms:.4g} ms")
    ax.set_ylim(0, float(np.max(heights)) / (headroom - 0.02))
    ax.set_xlim(0, hi * ms)
    ax.set_xlabel(r"RTT $\tau$ (ms)")
    ax.set_ylabel("probability density (1/ms)")
    ax.set_title("RTT model of the design")
    fig.tight_layout()
    place_legend(ax)
    return fig


@styled
def step_figure(result: DesignResult) -> Figure:
    """The linear loop's unit set-point step with and without F_sp (exact delay)."""
    fig, ax = plt.subplots(figsize=(8, 4.8))
    if result.plots:
        s, raw = result.plots.step, result.plots.step_without_filter
        ax.plot(raw.t, raw.y, color=COLOR["position"],
                label=f"b = {result.twodof.b:.3g}, no $F_{{sp}}$ "
                      f"(overshoot {100 * raw.overshoot:.2f} %)")
        ax.plot(s.t, s.y, color=COLOR["filtered"],
                label=rf"with $F_{{sp}}$, $\tau_{{sp}}$ = {result.twodof.tau_sp:.3g} s "
                      f"(overshoot {100 * s.overshoot:.2f} %)")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.0 + MAX_OVERSHOOT, color=COLOR["fit"], lw=0.7, ls=":",
               label=f"+{100 * MAX_OVERSHOOT:g} % (overshoot limit of the $F_{{sp}}$ choice)")
    ax.axhspan(0.98, 1.02, color=COLOR["band"], alpha=0.2, lw=0, gid="band-2pct",
               label="±2 % band")
    ax.set_xlabel("time from the set-point step (s)")
    ax.set_ylabel(r"$x / x_{ref}$ (-)")
    ax.set_title("Linear set-point step (exact delay, fixed-step simulation)")
    fig.tight_layout()
    place_legend(ax)
    return fig
