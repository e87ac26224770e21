"""Reduced-order nonlinear model of the servo-valve and cylinder (plant_parameters.md).

    T_v ẋ_s = sat(u) − x_s                              spool lag, |x_s| <= 1 (end stops)
    z = sign(x_s) · max(|x_s| − δ, 0)                    overlap dead-zone, |z| <= 1 − δ
    Q_L = z K sqrt(½ (P_S − sign(z) P_L))                orifice (paper eq. 1)
    Ṗ_L = (4E/V_t)(Q_L − Ā ẋ),   |P_L| <= P_S
    m ẍ = Ā P_L − F_f(ẋ)                                 force balance, end stops at 0 and stroke
    F_f(v) = sign(v)[F_c + (F_s − F_c) exp(−|v/v_s|^δ_s)] + σ_v v

One tick (0.5 ms by default) advances the state under a held valve command. Integrators:

- ``semi-implicit`` (default): Moreau-type time stepping with `substeps` per tick. The spool lag
  is integrated exactly (held input); velocity is updated first with viscous friction implicit
  and Coulomb/Stribeck friction as a set-valued force (the piston sticks when the driving
  impulse is below the friction bound: exact stiction, no regularised sign, so no stiffness);
  position and load pressure then use the new velocity (symplectic for the p–v oscillator).
- ``rk4``: classic RK4 on the same equations with sign(v) regularised as tanh(v/v_reg). Used as
  the fine-step reference (RK4 at a few µs); it needs tiny steps because of the regularisation.

Both accept scalars or NumPy arrays for the state: arrays of shape (N,) advance N independent
cylinders at once (the vectorised Monte Carlo of `hil sim`). One set of equations, two numeric
back-ends (`math` for scalars, where NumPy's per-call overhead would cost the real-time tick
too much, and NumPy for arrays): see `_ScalarOps` / `_ArrayOps`.

`bench/bench_plant_step.py` measures cost and error of each choice; README quotes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from hil.core.errors import ConfigError
from hil.plant.params import HydraulicParams
from hil.protocol.status import STATUS_END_STOP_HIGH, STATUS_END_STOP_LOW, STATUS_PRESSURE_LIMIT

Integrator = Literal["semi-implicit", "rk4"]
INTEGRATORS: tuple[str, ...] = ("semi-implicit", "rk4")



class _ScalarOps:
    exp = staticmethod(math.exp)
    sqrt = staticmethod(math.sqrt)
    tanh = staticmethod(math.tanh)
    fabs = staticmethod(abs)

    @staticmethod
    def sign(a: float) -> float:
        return (a > 0) - (a < 0)

    @staticmethod
    def where(cond: bool, a: float, b: float) -> float:
        return a if cond else b

    @staticmethod
    def clip(a: float, lo: float, hi: float) -> float:
        return lo if a < lo else hi if a > hi else a

    @staticmethod
    def maximum(a: float, b: float) -> float:
        return a if a > b else b

    @staticmethod
    def power(a: float, e: float) -> float:
        return a * a if e == 2.0 else a**e


class _ArrayOps:
    exp = staticmethod(np.exp)
    sqrt = staticmethod(np.sqrt)
    tanh = staticmethod(np.tanh)
    fabs = staticmethod(np.abs)
    sign = staticmethod(np.sign)
    where = staticmethod(np.where)
    clip = staticmethod(np.clip)
    maximum = staticmethod(np.maximum)

    @staticmethod
    def power(a: Any, e: float) -> Any:
        return a * a if e == 2.0 else np.power(a, e)


@dataclass
class CylinderState:
    """Position (m, from the retracted stop), velocity (m/s), load pressure (Pa), spool (-1..1).

    Fields are floats for one cylinder or arrays of shape (N,) for N at once.
    """

    position: Any
    velocity: Any
    load_pressure: Any
    spool: Any

    def copy(self) -> CylinderState:
        c = np.copy if isinstance(self.position, np.ndarray) else (lambda a: a)
        return CylinderState(c(self.position), c(self.velocity), c(self.load_pressure),
                             c(self.spool))


class Cylinder:
    """The simulated servo-valve cylinder, advanced one fixed tick at a time.

    Parameters
    ----------
    params : HydraulicParams
    tick_s : float
        The tick the state is advanced by per `step` (the real-time board's 0.5 ms).
    substeps : int
        Integration steps per tick.
    integrator : {"semi-implicit", "rk4"}
    initial_position : float
        Start position (m); the piston starts at rest with zero load pressure.
    n : int or None
        None: one cylinder with float state. An int: that many cylinders as arrays.
    v_reg : float
        Velocity scale of the regularised sign(v) of the ``rk4`` integrator (m/s).
    seed : int or None
        Seed of the sensor noise.
    compiled : bool
        One cylinder, semi-implicit: step with the compiled kernel (`hil.plant.kernel`,
        the same arithmetic) when numba is there. False: the interpreted reference.
    """

    def __init__(
        self,
        params: HydraulicParams,
        *,
        tick_s: float = 5e-4,
        substeps: int = 10,
        integrator: Integrator = "semi-implicit",
        initial_position: float = 0.05,
        n: int | None = None,
        v_reg: float = 1e-4,
        seed: int | None = None,
        compiled: bool = True,
    ) -> None:
        if integrator not in INTEGRATORS:
            raise ConfigError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if not (tick_s > 0 and math.isfinite(tick_s)):
            raise ConfigError(f"tick_s must be a positive number of seconds, got {tick_s!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ConfigError(f"substeps must be a positive integer, got {substeps!r}")
        if not 0 <= initial_position <= params.stroke:
            raise ConfigError(
                f"initial_position {initial_position!r} m is outside the stroke "
                f"0..{params.stroke} m"
            )
        self.params = params
        self.tick_s = float(tick_s)
        self.substeps = int(substeps)
        self.integrator = integrator
        self.n = n
        self.v_reg = float(v_reg)
        self._ops = _ScalarOps if n is None else _ArrayOps
        self._rng = np.random.default_rng(seed)
        self.state = self._initial_state(initial_position)
        self._kernel = None
        if compiled and n is None and integrator == "semi-implicit":
            from hil.plant import kernel

            if kernel.available():
                kernel.warm()  # compile or load now: never inside a tick
                self._kernel = kernel.step
                self._kernel_state = np.zeros(4)
                self._kernel_params = self.kernel_params()

    def kernel_params(self) -> np.ndarray:
        """The parameter vector of `hil.plant.kernel.step` for this cylinder's tick."""
        from hil.plant import kernel

        p, h = self.params, self.tick_s / self.substeps
        v = np.zeros(kernel.N_PARAMS)
        v[kernel.P_H] = h
        v[kernel.P_DECAY] = math.exp(-h / p.valve_time_constant)
        v[kernel.P_A], v[kernel.P_M] = p.mean_area, p.mass
        v[kernel.P_PS], v[kernel.P_BETA] = p.supply_pressure, p.hydraulic_stiffness
        v[kernel.P_K], v[kernel.P_DELTA] = p.flow_coefficient, p.overlap
        v[kernel.P_STROKE], v[kernel.P_FC] = p.stroke, p.coulomb_force
        v[kernel.P_DFS] = p.static_force - p.coulomb_force
        v[kernel.P_VS], v[kernel.P_DS] = p.stribeck_velocity, p.stribeck_exponent
        v[kernel.P_VISC] = 1.0 + h * p.viscous_friction / p.mass
        return v

    @property
    def compiled(self) -> bool:
        """True when `step` runs the compiled kernel."""
        return self._kernel is not None

    def _initial_state(self, x0: float) -> CylinderState:
        if self.n is None:
            return CylinderState(float(x0), 0.0, 0.0, 0.0)
        z = np.zeros(self.n)
        return CylinderState(z + x0, z.copy(), z.copy(), z.copy())

    def reset(self, initial_position: float = 0.05) -> None:
        self.state = self._initial_state(initial_position)

    # -- one tick -----------------------------------------------------------------------------
    def step(self, u: Any) -> CylinderState:
        """Advance one tick under the held valve command `u` (clipped to ±1; NaN counts as 0)."""
        if self.n is None:
            u = 0.0 if u != u else (-1.0 if u < -1.0 else 1.0 if u > 1.0 else float(u))
        else:
            u = np.clip(np.nan_to_num(np.asarray(u, dtype=float), nan=0.0), -1.0, 1.0)
        if self._kernel is not None:
            st, buf = self.state, self._kernel_state
            buf[0], buf[1], buf[2], buf[3] = st.position, st.velocity, st.load_pressure, st.spool
            self._kernel(buf, u, self.substeps, self._kernel_params)
            st.position, st.velocity, st.load_pressure, st.spool = buf.tolist()
        elif self.integrator == "semi-implicit":
            self._step_semi_implicit(u)
        else:
            self._step_rk4(u)
        return self.state

    def _step_semi_implicit(self, u: Any) -> None:
        p, o, s = self.params, self._ops, self.state
        h = self.tick_s / self.substeps
        spool_decay = math.exp(-h / p.valve_time_constant)
        a, m, ps, beta = p.mean_area, p.mass, p.supply_pressure, p.hydraulic_stiffness
        k, delta, stroke = p.flow_coefficient, p.overlap, p.stroke
        fc, dfs, vs, ds = p.coulomb_force, p.static_force - p.coulomb_force, \
            p.stribeck_velocity, p.stribeck_exponent
        visc = 1.0 + h * p.viscous_friction / m
        x, v, pl, xs = s.position, s.velocity, s.load_pressure, s.spool
        for _ in range(self.substeps):
            xs = u + (xs - u) * spool_decay
            z = o.sign(xs) * o.maximum(o.fabs(xs) - delta, 0.0)
            q = z * k * o.sqrt(o.maximum(0.5 * (ps - o.sign(z) * pl), 0.0))
            # Velocity: viscous implicit; Coulomb/Stribeck as a set-valued force bounded by
            # its magnitude at the current speed (F_s at rest): stick when it can hold.
            v_free = (v + h / m * a * pl) / visc
            bound = h / m * (fc + dfs * o.exp(-o.power(o.fabs(v / vs), ds))) / visc
            v = o.where(o.fabs(v_free) <= bound, 0.0, v_free - o.sign(v_free) * bound)
            x = x + h * v
            # End stops: inelastic, the pressure still evolves (with v = 0).
            stop = (x <= 0.0) | (x >= stroke) if self.n is not None else (x <= 0.0 or
                                                                          x >= stroke)
            x = o.clip(x, 0.0, stroke)
            v = o.where(stop, 0.0, v)
            pl = o.clip(pl + h * beta * (q - a * v), -ps, ps)
        s.position, s.velocity, s.load_pressure, s.spool = x, v, pl, xs

    def _derivatives(self, x: Any, v: Any, pl: Any, xs: Any, u: Any) -> tuple[Any, ...]:
        p, o = self.params, self._ops
        z = o.sign(xs) * o.maximum(o.fabs(xs) - p.overlap, 0.0)
        q = z * p.flow_coefficient * o.sqrt(o.maximum(0.5 * (p.supply_pressure
                                                               - o.sign(z) * pl), 0.0))
        stribeck = p.coulomb_force + (p.static_force - p.coulomb_force) * o.exp(
            -o.power(o.fabs(v / p.stribeck_velocity), p.stribeck_exponent))
        friction = o.tanh(v / self.v_reg) * stribeck + p.viscous_friction * v
        return (v, (p.mean_area * pl - friction) / p.mass,
                p.hydraulic_stiffness * (q - p.mean_area * v), (u - xs) / p.valve_time_constant)

    def _step_rk4(self, u: Any) -> None:
        p, o, s = self.params, self._ops, self.state
        h = self.tick_s / self.substeps
        y = (s.position, s.velocity, s.load_pressure, s.spool)
        f = self._derivatives
        for _ in range(self.substeps):
            k1 = f(*y, u)
            k2 = f(*(yi + 0.5 * h * ki for yi, ki in zip(y, k1, strict=True)), u)
            k3 = f(*(yi + 0.5 * h * ki for yi, ki in zip(y, k2, strict=True)), u)
            k4 = f(*(yi + h * ki for yi, ki in zip(y, k3, strict=True)), u)
            x, v, pl, xs = (yi + h / 6 * (a + 2 * b + 2 * c + d)
                            for yi, a, b, c, d in zip(y, k1, k2, k3, k4, strict=True))
            stop = (x <= 0.0) | (x >= p.stroke) if self.n is not None else (
                x <= 0.0 or x >= p.stroke)
            y = (o.clip(x, 0.0, p.stroke), o.where(stop, 0.0, v),
                 o.clip(pl, -p.supply_pressure, p.supply_pressure), o.clip(xs, -1.0, 1.0))
        s.position, s.velocity, s.load_pressure, s.spool = y

    # -- sensor and status ----------------------------------------------------------------------
    def measure(self) -> Any:
        """Measured position: quantised to the sensor resolution, plus seeded noise."""
        p, x = self.params, self.state.position
        if p.sensor_noise_std > 0:
            x = x + self._rng.normal(0.0, p.sensor_noise_std, size=None if self.n is None
                                     else self.n)
        if p.sensor_resolution > 0:
            x = (np.round(x / p.sensor_resolution) * p.sensor_resolution if self.n is not None
                 else round(x / p.sensor_resolution) * p.sensor_resolution)
        return x

    def status(self) -> int:
        """Status bits of a single cylinder (end stops, pressure limit)."""
        if self.n is not None:
            raise ConfigError("status() is per cylinder; the array form has no status bits")
        p, s = self.params, self.state
        bits = 0
        if s.position <= 0.0:
            bits |= STATUS_END_STOP_LOW
        if s.position >= p.stroke:
            bits |= STATUS_END_STOP_HIGH
        if abs(s.load_pressure) >= p.supply_pressure:
            bits |= STATUS_PRESSURE_LIMIT
        return bits
