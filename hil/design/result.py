"""`DesignResult`: everything `hil design` computes, as one object; JSON and controller TOML."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil import __version__
from hil.core.errors import ConfigError
from hil.core.jsonsafe import json_safe
from hil.design.controller import IDEAL, PidForm
from hil.design.discrete import DiscreteLoop
from hil.design.margins import Margins
from hil.design.pid import PidDesign
from hil.design.robust import RobustCheck
from hil.design.rtt import GammaFit
from hil.design.twodof import StepResponse, TwoDof
from hil.plant.linearize import Linearisation


@dataclass(frozen=True)
class PlantSummary:
    """The nominal plant P_nom(s) = num/den · e^{−s·delay} and where it came from."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float
    source: str
    gain_range: tuple[float, float]
    gain_range_source: str
    linearisation: Linearisation | None = None

    def coefficients(self) -> tuple[float | None, float | None, float | None]:
        """(b0, a1, a0) if P_nom has the form b0 / (s (s² + a1 s + a0)), else Nones."""
        den = np.asarray(self.den) / self.den[0]
        if len(self.num) == 1 and len(den) == 4 and den[3] == 0:
            return self.num[0] / self.den[0], float(den[1]), float(den[2])
        return None, None, None


@dataclass(frozen=True)
class RobustSummary:
    """Robust stability: the small-gain test for both delay readings and the exact analysis.

    Attributes
    ----------
    primary : RobustCheck
        The test with the chosen reading of the delay bound.
    other : RobustCheck
        The same with the other reading.
    peak_bound_t : float
        max ℓ(ω)|T(iω)|: what the test gives with the tightest possible weight (|W_U| = ℓ).
    exact_holds : bool
        Stable for every gain in the range and every delay in [0, τ_max] (exact).
    exact_worst_delay_margin_s, exact_worst_gain : float
    paper_claim : dict
        The paper's claim (τ_max = 0.11 s) under both readings and exactly.
    """

    primary: RobustCheck
    other: RobustCheck
    peak_bound_t: float
    exact_holds: bool
    exact_worst_delay_margin_s: float
    exact_worst_gain: float
    paper_claim: dict[str, Any]


@dataclass(frozen=True)
class DerivativeSummary:
    """The derivative of C(s) = kp + ki/s + kd s/(1 + s T_f) and, if it is filtered, what the
    filter costs.

    Attributes
    ----------
    form : PidForm
        How T_f was set (ideal, T_d/N or fixed).
    tf : float
        The designed T_f (s); 0 for the ideal derivative.
    reason : str
        Why this form: "asked for", "relative degree 1", the ideal one, or PI.
    ideal : PidDesign, optional
        The optimum with the ideal derivative (same plant, Ms, kd bound), if it exists.
    ideal_error : str, optional
        Why there is none (relative degree 1, infeasible, unbounded).
    pi : PidDesign, optional
        The PI optimum.
    pi_error : str, optional
        Why there is none.
    """

    form: PidForm
    tf: float
    reason: str
    ideal: PidDesign | None = None
    ideal_error: str | None = None
    pi: PidDesign | None = None
    pi_error: str | None = None

    def to_dict(self, pid: PidDesign) -> dict[str, Any]:
        """JSON-ready: the filter, and each comparison with ki_ratio = ki / its ki."""
        def other(d: PidDesign | None, error: str | None) -> dict[str, Any] | None:
            if d is None:
                return None if error is None else {"error": error}
            return {"kp": d.kp, "ki": d.ki, "kd": d.kd, "ms": d.ms_achieved,
                    "ki_ratio": pid.ki / d.ki}

        out: dict[str, Any] = {
            "filtered": self.form.filtered, "tf": self.tf, "n": self.form.n,
            "rule": "td_over_n" if self.form.n is not None else (
                "fixed" if self.form.tf is not None else "ideal"),
            "reason": self.reason,
        }
        if self.form.filtered:
            out["ideal"] = other(self.ideal, self.ideal_error)
            out["pi"] = other(self.pi, self.pi_error)
        return out


@dataclass(frozen=True)
class PlotData:
    """Curves the figures need (not part of the JSON)."""

    rtt_samples: np.ndarray | None
    step: StepResponse
    step_without_filter: StepResponse


@dataclass(frozen=True)
class DesignResult:
    """The outcome of `run_design`.

    Attributes
    ----------
    plant : PlantSummary
    rtt : GammaFit
    tau_nom, tau_max, tau_max_quantile : float
    pid : PidDesign
    margins : Margins
    robust : RobustSummary
    twodof : TwoDof
    overlap : float
        δ of the inverse dead-zone the controller applies.
    runtime_s : float
    discrete : DiscreteLoop
        Ms of the loop with the discrete controller at its period and ZOH.
    derivative : DerivativeSummary
        The derivative filter and what it costs.
    """

    plant: PlantSummary
    rtt: GammaFit
    tau_nom: float
    tau_max: float
    tau_max_quantile: float
    pid: PidDesign
    margins: Margins
    robust: RobustSummary
    twodof: TwoDof
    overlap: float
    runtime_s: float
    discrete: DiscreteLoop | None = None
    derivative: DerivativeSummary = field(
        default_factory=lambda: DerivativeSummary(form=IDEAL, tf=0.0, reason="ideal"))
    plots: PlotData | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """The nested, JSON-ready summary (SI units; fractions, not percent)."""
        b0, a1, a0 = self.plant.coefficients()
        lin = self.plant.linearisation
        plant: dict[str, Any] = {
            "b0": b0, "a1": a1, "a0": a0,
            "num": list(self.plant.num), "den": list(self.plant.den),
            "delay_s": self.plant.delay, "source": self.plant.source,
            "dev_k": lin.dev_k if lin else None,
            "dev_wn": lin.dev_wn if lin else None,
            "dev_zeta": lin.dev_zeta if lin else None,
            "gain_range": list(self.plant.gain_range),
            "gain_range_source": self.plant.gain_range_source,
        }
        if lin:
            plant["linearisation"] = lin.to_dict()
        r = self.robust
        p = self.pid
        tw = self.twodof
        return json_safe({
            "version": __version__,
            "plant": plant,
            "delay": {**self.rtt.to_dict(), "tau_nom": self.tau_nom, "tau_max": self.tau_max,
                      "tau_max_quantile": self.tau_max_quantile},
            "pid": {
                "kp": p.kp, "ki": p.ki, "kd": p.kd, "ms": p.ms_achieved, "ms_target": p.ms,
                "tangency_rad_s": list(p.tangency_rad_s),
                "tangency_distance": list(p.tangency_distance), "tf": p.tf,
            },
            "derivative": self.derivative.to_dict(p),
            "margins": self.margins.to_dict(),
            "robust": {
                "peak_wu_t": r.primary.peak_wu_t, "holds": r.primary.holds,
                "uncertainty_delay": r.primary.uncertainty_delay,
                "theta_range_s": list(r.primary.theta_range),
                "gain_range": list(r.primary.gain_range),
                "weight": _weight(r.primary), "cover_scale": r.primary.cover_scale,
                "peak_frequency_rad_s": r.primary.peak_frequency_rad_s,
                "peak_bound_t": r.peak_bound_t,
                r.other.uncertainty_delay: {
                    "peak_wu_t": r.other.peak_wu_t, "holds": r.other.holds,
                    "theta_range_s": list(r.other.theta_range), "weight": _weight(r.other),
                    "cover_scale": r.other.cover_scale,
                },
                "exact_holds": r.exact_holds,
                "exact_worst_delay_margin_s": r.exact_worst_delay_margin_s,
                "exact_worst_gain": r.exact_worst_gain,
                "paper_claim": r.paper_claim,
            },
            "filter": {"omega0": tw.omega0, "n": tw.n, "ms_with_filter": tw.ms_with_filter},
            "setpoint": {
                "b": tw.b, "tau_sp": tw.tau_sp, "omega_sp": tw.omega_sp, "mw": tw.mw,
                "mw_without_filter": tw.mw_without_filter, "overshoot": tw.overshoot,
                "overshoot_without_filter": tw.overshoot_without_filter,
                "settling_time_s": tw.settling_time_s,
            },
            "deadzone": {"overlap": self.overlap},
            "discrete": None if self.discrete is None else {
                "period_s": self.discrete.period_s, "ms": self.discrete.ms,
                "peak_rad_s": self.discrete.peak_rad_s},
            "runtime_s": self.runtime_s,
        })

    def controller_config(self) -> str:
        """The controller configuration as TOML text (the shape the controller law reads)."""
        b0, a1, a0 = self.plant.coefficients()
        lines = [
            "# Controller configuration written by `hil design` (hydraulic-hil "
            f"{__version__}).",
            "[pid]",
            f"kp = {_num(self.pid.kp)}",
            f"ki = {_num(self.pid.ki)}",
            f"kd = {_num(self.pid.kd)}",
        ]
        if self.pid.tf > 0:
            # The law filters its derivative with exactly the designed T_f.
            lines.append(f"derivative_tf = {_num(self.pid.tf)}        # s; kd s/(1 + s "
                         "derivative_tf)")
        lines += [
            "",
            "[setpoint]",
            f"b = {_num(self.twodof.b)}",
            f"tau_sp = {_num(self.twodof.tau_sp)}        # s; 0 means no set-point filter",
            "",
            "[filter]",
            f"n = {self.twodof.n}",
            f"omega0 = {_num(self.twodof.omega0)}        # rad/s; Fn(s) = 1/(1 + s/(2 n omega0))^2",
            "",
            "[deadzone]",
            f"overlap = {_num(self.overlap)}        # delta of the inverse dead-zone D(u)",
            "",
            "[design]          # provenance, informational",
            f"ms = {_num(self.pid.ms)}",
            f"tau_nom = {_num(self.tau_nom)}",
            f"tau_max = {_num(self.tau_max)}",
        ]
        if self.pid.form.n is not None:
            lines.append(f"derivative_n = {_num(self.pid.form.n)}        # T_f = kd/(N kp)")
        for name, value in (("b0", b0), ("a1", a1), ("a0", a0)):
            if value is not None:
                lines.append(f"{name} = {_num(value)}")
        lines.append(f"num = [{', '.join(_num(c) for c in self.plant.num)}]")
        lines.append(f"den = [{', '.join(_num(c) for c in self.plant.den)}]")
        lines.append(f"plant_delay = {_num(self.plant.delay)}")
        lines.append(f'version = "{__version__}"')
        return "\n".join(lines) + "\n"

    def write_controller_config(self, path: str | Path) -> None:
        """Write `controller_config()` to `path`."""
        try:
            Path(path).write_text(self.controller_config())
        except OSError as exc:
            raise ConfigError(f"cannot write controller configuration {path}: {exc}") from None


def _weight(check: RobustCheck) -> dict[str, float]:
    w = check.weight
    return {"k_w": w.k_w, "omega_z": w.omega_z, "xi_z": w.xi_z, "omega_p": w.omega_p,
            "xi_p": w.xi_p}


def _num(v: float) -> str:
    return repr(float(v))


