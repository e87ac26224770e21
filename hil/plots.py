"""Figures in the style of the paper (matplotlib, Agg: files only, no screen needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_response(path: str | Path, t: np.ndarray, reference: np.ndarray, position: np.ndarray,
                  *, rtt_t: np.ndarray | None = None, rtt_s: np.ndarray | None = None,
                  u_t: np.ndarray | None = None, u: np.ndarray | None = None,
                  filtered_reference: np.ndarray | None = None, title: str = "") -> Path:
    """Paper Figs. 8–10: top, reference and position with the RTT on its own axis; bottom,
    the control signal."""
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(9, 6),
                                      gridspec_kw={"height_ratios": [3, 2]})
    top.plot(t, reference, "k--", lw=1, label="$x_{ref}$")
    if filtered_reference is not None and u_t is not None:
        top.plot(u_t, filtered_reference, color="0.5", lw=1, label="$F_{sp}\\,x_{ref}$")
    top.plot(t, position, "b", lw=1.2, label="$x$")
    top.set_ylabel("position (m)")
    top.grid(True, alpha=0.3)
    lines, labels = top.get_legend_handles_labels()
    if rtt_t is not None and rtt_s is not None and len(rtt_s):
        ax = top.twinx()
        ax.plot(rtt_t, rtt_s, ".", color="tab:red", ms=2, alpha=0.6, label="RTT")
        ax.set_ylabel("RTT (s)", color="tab:red")
        ax.tick_params(axis="y", colors="tab:red")
        ax.set_ylim(0, max(0.15, float(np.nanmax(rtt_s)) * 1.1))
        more = ax.get_legend_handles_labels()
        lines, labels = lines + more[0], labels + more[1]
    top.legend(lines, labels, loc="upper right", fontsize=8)
    if title:
        top.set_title(title)
    if u_t is not None and u is not None:
        bottom.step(u_t, u, where="post", color="tab:green", lw=1)
    bottom.set_ylabel("control u")
    bottom.set_xlabel("time (s)")
    bottom.set_ylim(-1.05, 1.05)
    bottom.grid(True, alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
