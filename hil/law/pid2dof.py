"""The paper's 2DOF PID law (Fig. 6), discretised at the controller period.

    r_f = F_sp(r)                      set-point filter 1/(1 + s τ_sp)            (eq. 24)
    y_f, ẏ_f = F_n(y)                  measurement filter 1/(1 + s/(2 N ω0))²      (eq. 23)
    d_f = ẏ_f / (1 + s T_f)            the designed derivative filter (T_f = 0: d_f = ẏ_f)
    v = b kp r_f − kp y_f + I − kd d_f   (G_ff = b kp + ki/s on r_f, PID on y_f)    (eq. 22)
    İ = ki (r_f − y_f) + (sat(v) − v)/T_t     back-calculation anti-windup
    u = D(sat(v))                      inverse overlap dead-zone, |u| <= 1

`v` is in units of the valve opening z of the linearised plant; the opening saturates at
±(1 − δ) (the spool end stops), which is where the anti-windup acts. D(v) adds the overlap δ so
that the spool command `u` opens the valve by `v`.

Discretisation: Tustin (bilinear) throughout, so the discrete controller is the continuous one
at the warped frequency (2/T)·tan(ωT/2), with no half-sample phase lag. Both filters are
state-space systems discretised by scipy's `cont2discrete(method="bilinear")`; the derivative
is not a numerical difference but an output of the discretised F_n state (ẏ_f). With a
designed derivative filter (`derivative_tf` = T_f > 0: `hil design` on a plant of relative
degree 1, or when asked) one more first-order state gives d_f, so the feedback path is exactly
the designed C(s) = kp + ki/s + kd s/(1 + s T_f) times F_n. The integrator is trapezoidal:
I_k = S_k + (T/2)·ki·e_k with the running sum S_{k+1} = S_k + T·(ki·e_k + (sat(v_k) − v_k)/T_t).
Bound, checked by `tests/test_law.py`: both paths (C·F_n on y, G_ff·F_sp on r) are within 5 %
of the continuous ones below a fifth of the Nyquist frequency and within 25 % up to half of it
(the warping tan(ωT/2)/(ωT/2) is 1.034 at ω_N/5 and 1.27 at ω_N/2; roll-off terms inherit it).

The state is explicit (`LawState`) and every input may be a float or an array of shape (N,)
for N runs at once (the vectorised Monte Carlo of `hil sim`). This module never imports the
plant model: the controller process loads it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from hil.core.errors import ConfigError

DEFAULT_DESIGN_FILE = "controller_default.toml"


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and structure of the 2DOF law. `hil design --out` writes the file it loads."""

    kp: float
    ki: float
    kd: float
    omega0: float                    # rad/s, F_n corner is 2 N ω0
    b: float = 1.0                   # set-point weight on the proportional term
    tau_sp: float = 0.0              # s, set-point filter time constant (0: no filter)
    n: float = 5.0                   # N of F_n
    derivative_tf: float = 0.0       # s, T_f of kd s/(1 + s T_f) (0: ideal, only F_n filters)
    overlap: float = 0.36            # δ of the inverse dead-zone (0: no compensation)
    period_s: float = 0.01           # controller period (the paper's 10 ms)
    setpoint_filter: bool = True     # False: skip F_sp even when tau_sp > 0 (`--no-fsp`)
    antiwindup: bool = True          # False: plain integrator (`--no-antiwindup`)
    tracking_time_s: float | None = None  # T_t; None: sqrt(T_i T_d) (Åström–Hägglund)
    deadzone_band: float = 0.005     # |v| below this: D(v) is linear through 0 (no chatter)

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "b", "tau_sp", "overlap", "deadzone_band",
                     "derivative_tf"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"controller {name} must be a finite number >= 0, got "
                                  f"{value!r}")
        for name in ("omega0", "n", "period_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"controller {name} must be a finite number > 0, got "
                                  f"{value!r}")
        if not 0.5e-3 - 1e-12 <= self.period_s <= 1.0:
            raise ConfigError(f"controller period_s must be in [0.0005, 1] s, got "
                              f"{self.period_s!r}")
        if self.overlap >= 1:
            raise ConfigError(f"controller overlap must be < 1, got {self.overlap!r}")
        if self.tracking_time_s is not None and not self.tracking_time_s > 0:
            raise ConfigError(f"tracking_time_s must be > 0, got {self.tracking_time_s!r}")

    @property
    def output_limit(self) -> float:
        """|v| limit: the valve opening at the spool end stops, 1 − δ."""
        return 1.0 - self.overlap

    @property
    def tracking_time(self) -> float:
        if self.tracking_time_s is not None:
            return self.tracking_time_s
        if self.ki > 0 and self.kd > 0 and self.kp > 0:
            return math.sqrt((self.kp / self.ki) * (self.kd / self.kp))
        return self.kp / self.ki if self.ki > 0 and self.kp > 0 else self.period_s

    def with_(self, **changes: Any) -> ControllerConfig:
        return replace(self, **changes)

    @classmethod
    def from_toml_dict(cls, data: dict[str, Any], source: str = "<dict>",
                       **overrides: Any) -> ControllerConfig:
        """Read the `hil design --out` layout: [pid] [setpoint] [filter] [deadzone] [law]."""
        table = {"kp": ("pid", "kp"), "ki": ("pid", "ki"), "kd": ("pid", "kd"),
                 "derivative_tf": ("pid", "derivative_tf"), "b": ("setpoint", "b"),
                 "tau_sp": ("setpoint", "tau_sp"),
                 "n": ("filter", "n"), "omega0": ("filter", "omega0"),
                 "overlap": ("deadzone", "overlap")}
        values: dict[str, Any] = {}
        for name, (section, key) in table.items():
            if key in data.get(section, {}):
                values[name] = data[section][key]
        missing = [f"{table[n][0]}.{table[n][1]}" for n in ("kp", "ki", "kd", "omega0")
                   if n not in values]
        if missing:
            raise ConfigError(f"{source}: controller configuration lacks {', '.join(missing)}")
        known = {f.name for f in cls.__dataclass_fields__.values()}  # type: ignore[attr-defined]
        for key, value in data.get("law", {}).items():
            if key not in known:
                raise ConfigError(f"{source}: unknown key law.{key}")
            values[key] = value
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls(**values)
        except (TypeError, ConfigError) as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path | None, **overrides: Any) -> ControllerConfig:
        """Load a `hil design --out` file; None loads the shipped design of the paper's case
        (hil/data/controller_default.toml, written by `hil design --out`)."""
        if path is None:
            text = resources.files("hil.data").joinpath(DEFAULT_DESIGN_FILE).read_text()
            return cls.from_toml_dict(tomllib.loads(text), f"hil/data/{DEFAULT_DESIGN_FILE}",
                                      **overrides)
        try:
            data = tomllib.loads(Path(path).read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read controller configuration {path}: {exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        return cls.from_toml_dict(data, str(path), **overrides)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Lti:
    """A discrete state-space filter with explicit state (x has shape (n,) or (n, runs))."""

    def __init__(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray,
                 dt: float) -> None:
        ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), dt, method="bilinear")
        self.ad, self.bd, self.cd, self.dd = ad, bd[:, 0], cd, dd[:, 0]
        # x_ss = (I − A_d)^-1 B_d y0: the state that holds a constant input at rest.
        self._ss = np.linalg.solve(np.eye(len(ad)) - ad, self.bd)

    def steady_state(self, u0: Any) -> np.ndarray:
        return np.multiply.outer(self._ss, np.asarray(u0, dtype=float))

    def step(self, x: np.ndarray, u: Any) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(u, dtype=float)
        y = self.cd @ x + np.multiply.outer(self.dd, u)
        return y, self.ad @ x + np.multiply.outer(self.bd, u)


@dataclass
class LawState:
    """Everything the law remembers between periods."""

    setpoint: np.ndarray   # F_sp state
    feedback: np.ndarray   # F_n state
    integral: Any          # S, the integrator's running sum (units of v)


@dataclass
class LawOutput:
    u: Any                 # spool command sent to the valve, |u| <= 1
    v: Any                 # law output before saturation and dead-zone (opening units)
    p_term: Any
    i_term: Any
    d_term: Any
    reference_filtered: Any
    measurement_filtered: Any
    saturated: Any


def deadzone_inverse(v: Any, overlap: float, band: float) -> Any:
    """D(v): the spool command that opens the valve by v (paper, Fig. 6), limited to ±1."""
    v = np.asarray(v, dtype=float)
    if overlap == 0:
        return np.clip(v, -1.0, 1.0)
    if band > 0:
        inner = v * (1.0 + overlap / band)
        outer = v + overlap * np.sign(v)
        out = np.where(np.abs(v) < band, inner, outer)
    else:
        out = v + overlap * np.sign(v)
    return np.clip(out, -1.0, 1.0)


@dataclass
class TwoDofPid:
    """The 2DOF PID of the paper as a small callable with explicit, inspectable state.

    Call `reset(reference, measurement)` once (bumpless start: the first output is `u0`), then
    `update(reference, measurement)` once per period. `set_gains` changes gains bumplessly.
    `update(..., fresh=False)` marks a period without a new sample: the integrator holds.
    """

    config: ControllerConfig
    state: LawState | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self._build()

    def _build(self) -> None:
        cfg = self.config
        dt = cfg.period_s
        if cfg.setpoint_filter and cfg.tau_sp > 0:
            t = cfg.tau_sp
            self._fsp: _Lti | None = _Lti(np.array([[-1 / t]]), np.array([[1 / t]]),
                                          np.array([[1.0]]), np.array([[0.0]]), dt)
        else:
            self._fsp = None
        tf = 1.0 / (2.0 * cfg.n * cfg.omega0)
        if cfg.derivative_tf > 0:
            # F_n's two lags and the derivative filter: ẏ_f = (x1 − x2)/tf drives a third lag
            # of time constant T_f, whose state is the second output d_f.
            td = cfg.derivative_tf
            self._fn = _Lti(np.array([[-1 / tf, 0.0, 0.0], [1 / tf, -1 / tf, 0.0],
                                      [1 / (tf * td), -1 / (tf * td), -1 / td]]),
                            np.array([[1 / tf], [0.0], [0.0]]),
                            np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros((2, 1)), dt)
        else:
            # F_n as two first-order lags; second output is the derivative of y_f, exact.
            self._fn = _Lti(np.array([[-1 / tf, 0.0], [1 / tf, -1 / tf]]),
                            np.array([[1 / tf], [0.0]]),
                            np.array([[0.0, 1.0], [1 / tf, -1 / tf]]), np.zeros((2, 1)), dt)
        self._pending: ControllerConfig | None = None

    # -- lifecycle ----------------------------------------------------------------------------
    def reset(self, reference: Any, measurement: Any, u0: float = 0.0) -> None:
        """Start at rest on (reference, measurement) with output v = u0 (bumpless start).

        F_sp starts at the measurement, so the filtered reference leaves from where the piston
        is: after a watchdog trip or a stand-by the reference is approached through the filter,
        not stepped to (which made a step after a trip overshoot as if there were no F_sp)."""
        cfg = self.config
        y = np.asarray(measurement, dtype=float)
        if self._fsp:
            r = y + 0.0 * np.asarray(reference, dtype=float)
            sp = self._fsp.steady_state(r)
        else:
            r = np.asarray(reference, dtype=float)
            sp = np.zeros((0, *r.shape))
        fb = self._fn.steady_state(y)
        s0 = u0 - cfg.kp * (cfg.b * r - y) - 0.5 * cfg.period_s * cfg.ki * (r - y)
        self.state = LawState(sp, fb, np.asarray(s0 + 0.0 * y, dtype=float))
        self._pending = None

    GAINS = frozenset({"kp", "ki", "kd", "b", "tracking_time_s", "antiwindup"})

    def set_gains(self, **changes: Any) -> None:
        """Change gains (kp, ki, kd, b, T_t) without a bump in the output.

        The integrator absorbs the jump at the next update, where the filtered signals that the
        old and the new gains act on are known. Filters and period are structure, not gains:
        build a new law for those."""
        other = set(changes) - self.GAINS
        if other:
            raise ConfigError(f"set_gains changes gains only; {sorted(other)} need a new law")
        if self.state is not None and self._pending is None:
            self._pending = self.config
        self.config = self.config.with_(**changes)

    # -- one period ---------------------------------------------------------------------------
    def update(self, reference: Any, measurement: Any, *, fresh: Any = True) -> LawOutput:
        """One controller period. `fresh=False` (or False entries of an array, per run): no new
        sample since the last period, so the integrator holds."""
        if self.state is None:
            self.reset(reference, measurement)
        cfg, st = self.config, self.state
        assert st is not None
        if self._fsp is not None:
            (r_f,), st.setpoint = self._fsp.step(st.setpoint, reference)
        else:
            r_f = np.asarray(reference, dtype=float)
        (y_f, d_f), st.feedback = self._fn.step(st.feedback, measurement)
        e = r_f - y_f
        p = cfg.kp * (cfg.b * r_f - y_f)
        d = -cfg.kd * d_f  # d_f: ẏ_f, through the derivative filter if any
        if self._pending is not None:  # bumpless gain change: same v as the old gains give
            old = self._pending
            st.integral = st.integral + (old.kp * (old.b * r_f - y_f) - old.kd * d_f
                                         + 0.5 * old.period_s * old.ki * e) - (
                p + 0.5 * cfg.period_s * cfg.ki * e + d)
            self._pending = None
        i = st.integral + 0.5 * cfg.period_s * cfg.ki * e
        v = p + i + d
        limit = cfg.output_limit
        v_sat = np.clip(v, -limit, limit)
        ds = cfg.ki * e
        if cfg.antiwindup:
            ds = ds + (v_sat - v) / cfg.tracking_time
        st.integral = np.where(fresh, st.integral + cfg.period_s * ds, st.integral)
        u = deadzone_inverse(v_sat, cfg.overlap, cfg.deadzone_band)
        return LawOutput(u=u, v=v, p_term=p, i_term=i, d_term=d, reference_filtered=r_f,
                         measurement_filtered=y_f, saturated=v != v_sat)

    def coefficients(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The law as flat arrays for `hil.sim.kernel`: (gains and limits, the set-point
        filter, the measurement filter), the same discrete matrices `update` uses."""
        cfg = self.config
        law = np.array([cfg.kp, cfg.ki, cfg.kd, cfg.b, cfg.period_s, cfg.output_limit,
                        1.0 if cfg.antiwindup else 0.0, cfg.tracking_time, cfg.overlap,
                        cfg.deadzone_band])
        f = self._fsp
        fsp = np.array([1.0, f.ad[0, 0], f.bd[0], f.cd[0, 0], f.dd[0], f._ss[0]]) if f \
            else np.zeros(6)
        n = self._fn
        fn = np.concatenate([n.ad.ravel(), n.cd.ravel(), n.bd, n.dd, n._ss])
        # order: ad (4), cd (4), bd (2), dd (2), ss (2)
        return law, fsp, fn

    # -- analysis -----------------------------------------------------------------------------
    def frequency_response(self, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Discrete responses at z = e^{iωT}: feedback C_d F_n,d (y → −v, the derivative through
        its filter when `derivative_tf` > 0) and feedforward
        (r → v), linear part only (no saturation, no dead-zone), for comparison with the
        continuous design."""
        cfg = self.config
        z = np.exp(1j * np.asarray(omega) * cfg.period_s)

        def resp(lti: _Lti, row: int) -> np.ndarray:
            n = len(lti.ad)
            return np.array([lti.cd[row] @ np.linalg.solve(zi * np.eye(n) - lti.ad, lti.bd)
                             + lti.dd[row] for zi in z])

        yf, dyf = resp(self._fn, 0), resp(self._fn, 1)
        integ = 0.5 * cfg.period_s * (z + 1.0) / (z - 1.0)  # trapezoidal (Tustin)
        feedback = (cfg.kp + cfg.ki * integ) * yf + cfg.kd * dyf
        fsp = resp(self._fsp, 0) if self._fsp is not None else np.ones_like(z)
        feedforward = (cfg.b * cfg.kp + cfg.ki * integ) * fsp
        return feedback, feedforward


def continuous_frequency_response(config: ControllerConfig,
                                  omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The continuous design's C(iω) F_n(iω) and G_ff(iω) F_sp(iω),
    C = kp + ki/s + kd s/(1 + s T_f)."""
    s = 1j * np.asarray(omega)
    fn = 1.0 / (1.0 + s / (2 * config.n * config.omega0)) ** 2
    feedback = (config.kp + config.ki / s + config.kd * s / (1.0 + s * config.derivative_tf)) * fn
    fsp = 1.0 / (1.0 + s * config.tau_sp) if (config.setpoint_filter and config.tau_sp > 0) \
        else 1.0
    return feedback, (config.b * config.kp + config.ki / s) * fsp
