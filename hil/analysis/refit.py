"""The design method re-run on a session's fitted RTT model (`hil replay --refit`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.analysis.load import RecordedSession
from hil.recording.read import recording_info


def controller_config(design: dict[str, Any]) -> Any:
    from dataclasses import fields

    from hil.law.pid2dof import ControllerConfig

    known = {f.name for f in fields(ControllerConfig)}
    return ControllerConfig(**{k: v for k, v in design.items() if k in known})


def refit_design(fit: Any, design: dict[str, Any] | None, params: Any = None) -> dict[str, Any]:
    """Run the design method on the fitted RTT model (τ_nom its mean, τ_max its quantile) and
    set the redesigned gains and margins beside the session's, both on the same delayed plant.

    Raises
    ------
    DesignError
        If the design method finds no admissible design.
    """
    from hil.design.loop import Loop
    from hil.design.margins import compute_margins
    from hil.design.plant import DelayedPlant
    from hil.design.robust import exact_robust_stability
    from hil.design.run import run_design

    result = run_design(params=params, rtt_model=fit)
    gain_range = result.plant.gain_range
    plant = DelayedPlant(result.plant.num, result.plant.den, result.tau_nom)

    tw = result.twodof
    redesigned = {"kp": result.pid.kp, "ki": result.pid.ki, "kd": result.pid.kd,
                  "derivative_tf": result.pid.tf, "b": tw.b,
                  "tau_sp": tw.tau_sp, "omega0": tw.omega0, "ms": result.pid.ms_achieved,
                  "margins": result.margins.to_dict(),
                  "robust_to_tau_max": result.robust.exact_holds,
                  "worst_delay_margin_s": result.robust.exact_worst_delay_margin_s}
    session = None
    if design is not None and all(k in design for k in ("kp", "ki", "kd")):
        # The session's gains on the design's own loop (no Fn), as the redesign's are.
        kp, ki, kd = (float(design[k]) for k in ("kp", "ki", "kd"))
        loop = Loop(plant=plant, kp=kp, ki=ki, kd=kd,
                    derivative_tf=float(design.get("derivative_tf", 0.0)))
        ms = float(np.max(np.abs(1.0 / (1.0 + loop.response(loop.grid())))))
        holds, worst, _ = exact_robust_stability(loop, result.tau_max, gain_range)
        session = {"kp": kp, "ki": ki, "kd": kd,
                   **{k: design.get(k) for k in ("b", "tau_sp", "omega0")}, "ms": ms,
                   "margins": compute_margins(loop, gain_range).to_dict(),
                   "robust_to_tau_max": holds, "worst_delay_margin_s": worst}
    return {"tau_nom_s": result.tau_nom, "tau_max_s": result.tau_max,
            "tau_max_quantile": result.tau_max_quantile, "gain_range": list(gain_range),
            "session": session, "redesigned": redesigned}


def design_command(s: RecordedSession, rtt_quantum: float) -> str:
    """The `hil design` command that makes the redesign from the recording itself (with the
    shipped plant: `hil replay --params` adds its own)."""
    import shlex

    with_rtt = [p for p in s.paths if recording_info(p).message_counts.get("/link/rtt")]
    if len(with_rtt) == 1:
        source = str(with_rtt[0])
    else:
        folders = {p.parent for p in with_rtt}
        source = str(folders.pop()) if len(folders) == 1 else str(with_rtt[0])
    words = ["hil", "design", "--rtt-samples", source]
    if rtt_quantum:
        words += ["--rtt-quantum", f"{rtt_quantum:g}"]
    return shlex.join(words + ["--out", "redesigned.toml"])
