"""Every figure, rendered from real runs: a 6 s `hil lab` session (three processes over real
sockets), `hil sim` and `hil design`. What can be checked is: every axis says what it shows
and in which unit, the legends sit inside the figure and clear of the data, and the artists a
reader looks for (the ±2 % band, rise and settling where `hil.sim.metrics` measured them, the RTT's
mean and p99, the KS gap, the tick period) are there, at the numbers the analysis reports."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.legend import Legend
from matplotlib.lines import Line2D
from matplotlib.text import Text
from matplotlib.transforms import Bbox

from hil.analysis.plots import U_LABEL
from hil.commands.main import build_parser, main

UNIT = re.compile(r"\([^()]+\)\s*$")  # "position (m)", "magnitude (-)": a unit at the end


# ---- the runs --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lab_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("figures") / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--duration", "6", "--no-live",
                        "--out", str(out), "--seed", "3"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def lab(lab_dir: Path) -> Iterator[tuple[Any, dict[str, Figure]]]:
    from hil.analysis import analyse, figures

    report = analyse(lab_dir)
    figs = figures(report)
    yield report, figs
    for fig in figs.values():
        plt.close(fig)


def _sim(scenario: str, duration: float = 7.0) -> tuple[Any, dict[str, Any], Figure]:
    from hil.commands.sim import response_figure, settings_from_args
    from hil.sim.engine import simulate

    args = build_parser().parse_args(["sim", "--scenario", scenario, "--duration",
                                      str(duration), "--seed", "1"])
    controller, settings, params = settings_from_args(args)
    result = simulate(controller, settings, params=params)
    metrics = result.metrics()
    return result, metrics, response_figure(result, metrics, scenario)


@pytest.fixture(scope="module")
def design() -> Iterator[tuple[Any, dict[str, Figure]]]:
    from hil.design import run_design
    from hil.design.plots import figures

    result = run_design()
    figs = figures(result)
    yield result, figs
    for fig in figs.values():
        plt.close(fig)


# ---- generic checks --------------------------------------------------------------------------

def _renderer(fig: Figure) -> Any:
    fig.canvas.draw()
    return fig.canvas.get_renderer()  # type: ignore[attr-defined]


def _data_axes(fig: Figure) -> list[Axes]:
    return [ax for ax in fig.axes if ax.axison and (ax.lines or ax.patches or ax.collections)]


def _has_label(ax: Axes, which: str) -> bool:
    label = (ax.get_xlabel() if which == "x" else ax.get_ylabel()).strip()
    return bool(label) and bool(UNIT.search(label.replace("\n", " ")))


def assert_axes_labelled(fig: Figure) -> None:
    """Every axis with data names its quantity and unit; a panel without its own x label
    shares its x axis with one that has it (stacked time panels)."""
    for ax in _data_axes(fig):
        assert _has_label(ax, "y"), f"y label without a unit: {ax.get_ylabel()!r}"
        if not _has_label(ax, "x"):
            siblings = ax.get_shared_x_axes().get_siblings(ax)
            assert any(_has_label(s, "x") for s in siblings if s is not ax), \
                f"x label without a unit: {ax.get_xlabel()!r} ({ax.get_title()!r})"


def _legends(fig: Figure) -> list[Legend]:
    found = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [*found, *fig.legends]


def _line_crosses(line: Line2D, box: Bbox, renderer: Any) -> bool:
    if not line.get_window_extent(renderer).overlaps(box):
        return False  # the bounding boxes are apart: nothing to look at more closely
    # a line's bounding box may span the axes (a time series): then look at the line itself
    path = line.get_transform().transform_path(line.get_path())
    return bool(path.intersects_bbox(box, filled=False))


def _visible_part(ax: Axes, box: Bbox) -> Bbox | None:
    """The part of the box over the axes' area, where its data are drawn (clipped)."""
    return Bbox.intersection(box, ax.get_window_extent())


def assert_legends_clear(fig: Figure, expected: int) -> None:
    """`expected` legends, each inside the figure, crossing no data line, bar, filled area or
    text of any axes."""
    renderer = _renderer(fig)
    legends = _legends(fig)
    assert len(legends) == expected, [lg.get_texts() for lg in legends]
    page = fig.bbox
    for legend in legends:
        box = legend.get_window_extent(renderer)
        assert page.x0 - 1 <= box.x0 and box.x1 <= page.x1 + 1 and page.y0 - 1 <= box.y0 \
            and box.y1 <= page.y1 + 1, f"legend outside the figure: {box} in {page}"
        for ax in fig.axes:
            for text in ax.texts:
                assert not text.get_window_extent(renderer).overlaps(box), \
                    f"legend covers the text {text.get_text()!r}"
            over = _visible_part(ax, box)
            if over is None or over.width <= 0 or over.height <= 0:
                continue
            for line in ax.lines:
                assert not _line_crosses(line, over, renderer), \
                    f"legend covers {line.get_label()!r} ({ax.get_title()!r})"
            for patch in ax.patches:
                extent = patch.get_window_extent(renderer)
                assert not (extent.overlaps(over) and extent.width > 0 and extent.height > 0
                            and patch.get_transform().transform_path(patch.get_path())
                            .intersects_bbox(over, filled=True)), \
                    f"legend covers a bar or patch in {ax.get_title()!r}"
            for coll in ax.collections:
                for path in coll.get_paths():
                    p = coll.get_transform().transform_path(path)
                    assert not p.intersects_bbox(over, filled=True), \
                        f"legend covers {coll.get_label()!r} ({ax.get_title()!r})"


def _gid(ax: Axes, gid: str) -> list[Any]:
    return [a for a in (*ax.lines, *ax.patches, *ax.collections) if a.get_gid() == gid]


def _axes_by_ylabel(fig: Figure, start: str) -> list[Axes]:
    return [ax for ax in fig.axes if ax.get_ylabel().startswith(start)]


def _legend_text(fig: Figure) -> str:
    return " | ".join(t.get_text() for lg in _legends(fig) for t in lg.get_texts())


# ---- the lab session's figures ---------------------------------------------------------------

def test_the_lab_writes_every_figure(lab_dir: Path) -> None:
    for name in ("response.png", "rtt_histogram.png", "lateness.png"):
        data = (lab_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name


def check_response(fig: Figure, steps: list[dict[str, Any]], *, fsp: bool, delay: str,
                   design: dict[str, Any]) -> None:
    """What the response figure must show, against the per-step metrics it was given."""
    assert_axes_labelled(fig)
    assert_legends_clear(fig, expected=1)
    pos = _axes_by_ylabel(fig, "position (m)")
    assert len(pos) == 2, "the whole record and the zoom"
    main_ax, zoom = sorted(pos, key=lambda ax: ax.get_position().width, reverse=True)
    # one time axis from the first reference step, the plant-only time before it left out
    assert steps and steps[0]["start_s"] == pytest.approx(0.0, abs=0.02)
    x0, x1 = main_ax.get_xlim()
    assert -1.0 < x0 <= 0.0 < x1
    # the ±2 % band of every step, its rise and settling where hil.sim.metrics put them
    bands = _gid(main_ax, "band-2pct")
    assert len(bands) == len(steps)
    for band, st in zip(bands, steps, strict=True):
        ys = band.get_paths()[0].vertices[:, 1]
        half = 0.02 * abs(st["after_m"] - st["before_m"])
        assert ys.min() == pytest.approx(st["after_m"] - half)
        assert ys.max() == pytest.approx(st["after_m"] + half)
    (settle,) = _gid(main_ax, "settle")
    settled = [st["start_s"] + st["settling_time_2_s"] for st in steps
               if st["settling_time_2_s"] is not None]
    assert np.allclose(settle.get_xdata(), settled)
    (rise,) = _gid(main_ax, "rise")
    starts = [st["start_s"] + st["rise_start_s"] for st in steps if st["rise_time_s"]]
    assert np.allclose(np.asarray(rise.get_xdata())[0::2], starts)
    assert np.allclose(np.diff(np.asarray(rise.get_xdata()))[0::2],
                       [st["rise_time_s"] for st in steps if st["rise_time_s"]])
    # the zoom marks the same numbers of its step
    assert _gid(zoom, "band-2pct") and _gid(zoom, "rise")
    k = int(re.search(r"step (\d+)", zoom.get_title()).group(1)) - 1  # type: ignore[union-attr]
    if steps[k]["settling_time_2_s"] is not None:
        (line,) = _gid(zoom, "settle")
        assert line.get_xdata()[0] == pytest.approx(steps[k]["start_s"]
                                                    + steps[k]["settling_time_2_s"])
    # F_sp x_ref only where the law filtered the reference
    labels = [line.get_label() for line in main_ax.lines]
    assert any("F_{sp}" in lab for lab in labels) == fsp, labels
    # the error, the valve opening and the RTT each on a panel of their own
    assert _axes_by_ylabel(fig, "error")
    (valve,) = [ax for ax in fig.axes if ax.get_ylabel().replace("\n", " ") == U_LABEL]
    assert valve.get_ylim() == pytest.approx((-1.08, 1.08))
    (rtt,) = _axes_by_ylabel(fig, "RTT (ms)")
    assert rtt.lines and not any("RTT" in lab for lab in labels)
    title = fig.get_suptitle()
    assert delay in title
    for key, digits in (("kp", 4), ("ki", 4), ("kd", 4), ("b", 3)):
        assert f"{key} = {float(design[key]):.{digits}g}," in title, (key, title)


def test_response_of_the_lab_session(lab: tuple[Any, dict[str, Figure]]) -> None:
    report, figs = lab
    delay = report.session.metadata["session"]["netem"]["delay"]
    check_response(figs["response.png"], report.tracking["per_step"], fsp=True, delay=delay,
                   design=report.design)


def test_rtt_histogram_of_the_lab_session(lab: tuple[Any, dict[str, Figure]]) -> None:
    report, figs = lab
    fig = figs["rtt_histogram.png"]
    assert_axes_labelled(fig)
    assert_legends_clear(fig, expected=2)
    hist, cdf = fig.axes
    # mean and p99 where the report has them
    (mean,) = _gid(hist, "mean")
    (p99,) = _gid(hist, "p99")
    assert mean.get_xdata()[0] == pytest.approx(report.rtt["mean_s"] * 1e3)
    assert p99.get_xdata()[0] == pytest.approx(report.rtt["p99_s"] * 1e3)
    # bins no wider than Freedman-Diaconis asks, on the plant's 0.5 ms tick grid
    x = np.asarray(report.session.table("/link/rtt")["rtt_s"], dtype=float)
    q75, q25 = np.percentile(x, [75, 25])
    fd = 2 * (q75 - q25) / np.cbrt(x.size)
    widths = {round(p.get_width(), 9) for p in hist.patches}
    assert len(widths) == 1
    width = widths.pop() / 1e3
    assert width <= max(fd, 5e-4) + 5e-4 + 1e-9
    assert width / 5e-4 == pytest.approx(round(width / 5e-4), abs=1e-6)
    populated = sum(p.get_height() > 0 for p in hist.patches)
    assert populated >= 12, f"{populated} populated bins"
    # the CDFs beside it, the KS gap drawn at the size the fit reports
    (gap,) = _gid(cdf, "ks")
    assert np.ptp(gap.get_ydata()) == pytest.approx(report.rtt_fit.ks_statistic, abs=1e-9)
    assert f"KS D = {report.rtt_fit.ks_statistic:.3f}" in _legend_text(fig)


def test_lateness_of_the_lab_session(lab: tuple[Any, dict[str, Figure]]) -> None:
    _, figs = lab
    fig = figs["lateness.png"]
    assert_axes_labelled(fig)
    assert_legends_clear(fig, expected=1)
    (ax,) = fig.axes
    (period,) = _gid(ax, "period")
    assert period.get_xdata()[0] == pytest.approx(500.0)
    assert "500 µs" in period.get_label()
    assert ax.get_yscale() == "log" and _gid(ax, "p99")


# ---- hil sim ---------------------------------------------------------------------------------

@pytest.mark.parametrize("scenario,fsp", [("paper-wifi-fsp", True), ("paper-ethernet", False)])
def test_response_of_hil_sim(scenario: str, fsp: bool) -> None:
    from dataclasses import asdict

    result, metrics, fig = _sim(scenario)
    try:
        check_response(fig, metrics["per_step"], fsp=fsp, delay=result.settings.delay,
                       design=asdict(result.controller))
        assert f"scenario {scenario}" in fig.get_suptitle()
    finally:
        plt.close(fig)


def test_hil_sim_writes_its_figure(tmp_path: Path) -> None:
    png = tmp_path / "sim.png"
    assert main(["sim", "--scenario", "paper-wifi", "--duration", "4", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---- hil design ------------------------------------------------------------------------------

def _outside_math(text: str) -> str:
    return re.sub(r"\$[^$]*\$", "", text)


def test_design_figures(design: tuple[Any, dict[str, Figure]]) -> None:
    result, figs = design
    assert set(figs) == {"nyquist.png", "robust.png", "rtt.png", "step.png"}
    for name, fig in figs.items():
        assert_axes_labelled(fig)
        expected = 1
        assert_legends_clear(fig, expected=expected)
        for text in [*(t.get_text() for lg in _legends(fig) for t in lg.get_texts()),
                     *(ax.get_title() for ax in fig.axes)]:
            bare = _outside_math(text)
            assert "^{" not in bare and "_{" not in bare, f"{name}: raw TeX {text!r}"
    robust = figs["robust.png"].axes[0]
    assert robust.get_ylabel() == "magnitude (-)"
    assert any(r"W_U(j\omega)" in t.get_text() for t in robust.get_legend().get_texts())
    assert _gid(figs["rtt.png"].axes[0], "mean") and _gid(figs["rtt.png"].axes[0], "tau-max")
    assert _gid(figs["step.png"].axes[0], "band-2pct")


def test_nyquist_labels_do_not_overlap(design: tuple[Any, dict[str, Figure]]) -> None:
    result, figs = design
    fig = figs["nyquist.png"]
    renderer = _renderer(fig)
    for ax in fig.axes:
        labels = [t for t in ax.texts if t.get_gid() == "tangency-label"]
        assert len(labels) == len(result.pid.tangency_rad_s) >= 3
        # the text's own box, not the arrow that an Annotation's extent includes
        boxes = [Text.get_window_extent(t, renderer) for t in labels]
        for i, a in enumerate(boxes):
            assert fig.bbox.contains(a.x0, a.y0) and fig.bbox.contains(a.x1, a.y1)
            for b in boxes[i + 1:]:
                assert not a.overlaps(b), "two P labels overlap"
