"""The figures of a design, as PNG files (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.design.loop import Loop  # noqa: E402
from hil.design.plant import DelayedPlant  # noqa: E402
from hil.design.result import DesignResult  # noqa: E402
from hil.design.robust import theta_range, uncertainty_bound  # noqa: E402
from hil.errors import ConfigError  # noqa: E402


def write_plots(result: DesignResult, directory: str | Path) -> list[Path]:
    """Write nyquist.png, robust.png, rtt.png and step.png into `directory`; returns the paths."""
    out = Path(directory)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create plot directory {out}: {exc}") from None
    plant = DelayedPlant(result.plant.num, result.plant.den, result.plant.delay)
    loop = Loop(plant=plant, kp=result.pid.kp, ki=result.pid.ki, kd=result.pid.kd,
                derivative_tf=result.pid.tf)
    paths = [_nyquist(result, loop, out / "nyquist.png"), _robust(result, loop,
                                                                  out / "robust.png"),
             _rtt(result, out / "rtt.png"), _step(result, out / "step.png")]
    return paths


def _nyquist(result: DesignResult, loop: Loop, path: Path) -> Path:
    w = loop.grid(1000)
    w = w[(w > 1e-1 * result.margins.crossover_rad_s)]
    lw = loop.response(w)
    r = 1.0 / result.pid.ms
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    th = np.linspace(0, 2 * np.pi, 400)
    # Left: the whole picture; right: zoom on the touching points near the origin.
    for ax, (xl, yl) in zip(axes, (((-2.5, 1.0), (-2.0, 1.5)), ((-0.35, 0.1), (-0.45, 0.15))),
                            strict=True):
        ax.plot(lw.real, lw.imag, label="L(iω) = C P_nom")
        ax.plot(-1 + r * np.cos(th), r * np.sin(th), "r--", label=f"r = 1/Ms = {r:.3f}")
        for i, wt in enumerate(result.pid.tangency_rad_s, start=1):
            pt = loop.response(np.array([wt]))[0]
            ax.plot(pt.real, pt.imag, "ko")
            ax.annotate(f"P{i}: {wt:.4g} rad/s", (pt.real, pt.imag),
                        textcoords="offset points", xytext=(6, 6 - 14 * (i % 2)))
        ax.plot([-1], [0], "r+")
        ax.set_xlim(*xl)
        ax.set_ylim(*yl)
        ax.set_aspect("equal")
        ax.grid(True)
        ax.set_xlabel("Re")
        ax.set_ylabel("Im")
    axes[0].legend(loc="lower right")
    axes[1].set_title("zoom")
    axes[0].set_title(f"Nyquist: kp={result.pid.kp:.4g}, ki={result.pid.ki:.4g}, "
                      f"kd={result.pid.kd:.4g}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _robust(result: DesignResult, loop: Loop, path: Path) -> Path:
    w = loop.grid(300)
    lw = loop.response(w)
    t = np.abs(lw / (1 + lw))
    rp = result.robust.primary
    wu = np.abs(rp.weight.response(w))
    bound = uncertainty_bound(w, rp.gain_range,
                              theta_range(rp.uncertainty_delay, result.tau_nom, result.rtt.loc,
                                          result.tau_max))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.loglog(w, t, label="|T|")
    ax.loglog(w, wu * t, label=f"|W_U T| ({rp.uncertainty_delay}), peak {rp.peak_wu_t:.3f}")
    ax.loglog(w, wu, ":", label="|W_U|")
    ax.loglog(w, bound, "--", label="max |k e^{-iωθ} − 1|")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlim(w[0], w[-1])
    ax.set_ylim(1e-3, 10)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_xlabel("ω (rad/s)")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("Robust stability: ||W_U T||∞ < 1 is sufficient")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _rtt(result: DesignResult, path: Path) -> Path:
    g = result.rtt
    samples = result.plots.rtt_samples if result.plots else None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    hi = max(g.ppf(0.9995), result.tau_max) * 1.1
    q = g.quantum if g.quantum > 0 else 0.01
    label = f"{0 if samples is None else len(samples)} samples"
    if samples is None or not len(samples):
        # No data: what the model predicts a 0.01 s-quantised measurement would look like.
        samples = np.round(g.rvs(5000, seed=0) / q) * q
        label = f"5000 seeded model draws, quantised to {q:g} s"
    edges = np.arange(np.min(samples) - q / 2, max(np.max(samples), hi) + q, q)
    ax.hist(samples, bins=edges, density=True, alpha=0.5, label=label)
    hi = max(hi, float(np.max(samples)) * 1.05)
    x = np.linspace(g.loc, hi, 600)
    ax.plot(x, g.pdf(x), "r", label=f"shifted gamma: shape {g.shape:.3g}, scale {g.scale:.3g} s,"
            f" loc {g.loc:.3g} s")
    ax.axvline(result.tau_nom, color="g", ls="--", label=f"τ_nom = {result.tau_nom:.4g} s")
    ax.axvline(result.tau_max, color="m", ls="--",
               label=f"τ_max = q{result.tau_max_quantile:g} = {result.tau_max:.4g} s")
    ax.set_xlabel("RTT τ (s)")
    ax.set_ylabel("density (1/s)")
    ax.legend(fontsize=8)
    ax.set_title("RTT distribution")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _step(result: DesignResult, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    if result.plots:
        s, raw = result.plots.step, result.plots.step_without_filter
        ax.plot(raw.t, raw.y, label=f"b = {result.twodof.b:.3g}, no F_sp "
                f"(overshoot {100 * raw.overshoot:.2f} %)")
        ax.plot(s.t, s.y, label=f"with F_sp, τ_sp = {result.twodof.tau_sp:.3g} s "
                f"(overshoot {100 * s.overshoot:.2f} %)")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.005, color="r", lw=0.6, ls=":", label="+0.5 %")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("x / x_ref")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Linear set-point step (exact delay, fixed-step simulation)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
