"""The tracking tables `hil sim` and `hil replay` print: readable in an 80-column terminal
(millimetres and per cent keep the numbers short; a cell that still does not fit folds onto a
second line instead of being cut)."""

from __future__ import annotations

from typing import Any

#: Steps listed in the text report (all of them are in --json).
MAX_STEP_ROWS = 20


def fmt(value: Any, scale: float = 1.0, digits: int = 4) -> str:
    """A number for a table: `digits` significant digits after `scale`; None as "-"."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int | float):
        return f"{value * scale:.{digits}g}"
    return str(value)


def step_table(tracking: dict[str, Any], title: str) -> Any:
    """One row per step (start time from the first step, levels, overshoot, rise, settling
    into 2 %, swings through the target, steady-state error), then the worst over all steps;
    the 5 % settling time is in the JSON."""
    from rich.table import Table

    table = Table(title=title)
    for col in ("t (s)", "step (mm)", "overshoot", "rise (s)", "ts 2% (s)", "swings",
                "sse (mm)"):
        table.add_column(col, justify="right", overflow="fold")
    steps = tracking.get("per_step") or []
    shown = steps[:MAX_STEP_ROWS]
    for st in shown:
        table.add_row(f"{st['start_s']:.2f}",  # 10 ms: the controller's period
                      f"{fmt(st['before_m'], 1e3)}→{fmt(st['after_m'], 1e3)}",
                      percent(st["overshoot"]), fmt(st["rise_time_s"]),
                      fmt(st["settling_time_2_s"]), fmt(st.get("oscillations")),
                      fmt(st["steady_state_error_m"], 1e3, 3))
    if len(steps) > len(shown):
        table.add_row("…", f"{len(steps) - len(shown)} more", "(--json)", "", "", "", "")
    table.add_row("all", "", percent(tracking["overshoot"]), fmt(tracking["rise_time_s"]),
                  fmt(tracking["settling_time_2_s"]), fmt(tracking.get("oscillations")),
                  fmt(tracking["steady_state_error_m"], 1e3, 3), style="bold")
    return table


def percent(value: float | None) -> str:
    return "-" if value is None else f"{value * 100:.3g} %"


def tracking_summary(tracking: dict[str, Any]) -> str:
    """The whole-record numbers under the step table."""
    return (f"IAE {fmt(tracking['iae'])} m·s, u peak {fmt(tracking.get('u_peak'))}, u rms "
            f"{fmt(tracking.get('u_rms'))}, unstable: {fmt(tracking['unstable'])}")
