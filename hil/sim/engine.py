"""Offline closed loop (`hil sim`): the plant model and the 2DOF law with a delay channel
between them, on simulated time (no sleeping).

Timing, as the real nodes will run:

- the plant ticks every `tick_s` (0.5 ms): it publishes sample j (the measured position at
  t = j·tick) and then steps the model under the newest command that has arrived (ZOH);
- the controller runs every `period_s` on the newest sample that has arrived (largest
  sequence number), and its command echoes that sample;
- each sample gets an uplink delay and each command a downlink delay, drawn per message from
  the round-trip delay model split over the two directions (`DelayModel.split`); by default
  each direction keeps message order, as the paper's TCP link does (`order="fifo"`: the
  delays of an order-keeping queue whose output has the model's distribution,
  `hil.channel.FifoProcess`), or messages overtake each other (`order="independent"`, zenoh);
- the plant measures the RTT of every command it receives as (tick at which it sees the
  command) − (stamp of the echoed sample), exactly as plant_node does. It therefore includes the
  controller's wait for its next period and the plant's tick quantisation on top of the network
  delay.

With `runs=N` the N delay realisations advance together as arrays (the plant model and the law
are vectorised; there is no Python loop over runs). Which sample the controller sees and which
command the plant applies depend only on the delays, so they are computed up front for all runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from hil.channel import DEFAULT_DELAY_SPEC, make_process, parse_delay, parse_split
from hil.core.errors import ConfigError
from hil.law.pid2dof import ControllerConfig, TwoDofPid
from hil.law.profiles import DEFAULT_PROFILE_SPEC, Profile, parse_profile
from hil.plant.linear import LinearCylinder
from hil.plant.model import Cylinder
from hil.plant.params import HydraulicParams
from hil.sim.metrics import METRIC_NAMES, distribution, find_steps, scalar, tracking_metrics

PlantKind = Literal["nonlinear", "linear"]


@dataclass(frozen=True)
class SimSettings:
    """What to simulate. Defaults: the paper's square pulse over the paper's RTT model."""

    duration_s: float = 6.0
    tick_s: float = 5e-4
    delay: str = DEFAULT_DELAY_SPEC
    delay_scale: float = 1.0
    #: how the RTT is shared between the directions, netem's `netem.split`: "rtt" puts it all on
    #: the command (netem's default: each command released at the echoed sample's stamp plus
    #: one draw), a number in [0, 1] is the uplink's share (`DelayModel.split`)
    split: str | float = "rtt"
    seed: int = 0
    runs: int = 1
    profile: str = DEFAULT_PROFILE_SPEC
    plant: PlantKind = "nonlinear"
    integrator: str = "semi-implicit"
    substeps: int = 10
    order: str = "fifo"  # "fifo": each direction keeps message order (TCP, the paper's link);
    #                      "independent": one draw per message, messages overtake (zenoh)

    @property
    def uplink_fraction(self) -> float:
        """The uplink's share of the RTT: 0 for "rtt", the whole round trip on the command."""
        return 0.0 if self.split == "rtt" else float(self.split)

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ConfigError(f"duration must be > 0 s, got {self.duration_s!r}")
        if self.runs < 1:
            raise ConfigError(f"runs must be >= 1, got {self.runs!r}")
        object.__setattr__(self, "split", parse_split(self.split))
        if not self.delay_scale >= 0:
            raise ConfigError(f"delay scale must be >= 0, got {self.delay_scale!r}")
        if self.order not in ("fifo", "independent"):
            raise ConfigError(f"order must be 'fifo' or 'independent', got {self.order!r}")
        if self.plant not in ("nonlinear", "linear"):
            raise ConfigError(f"plant must be 'nonlinear' or 'linear', got {self.plant!r}")


@dataclass
class SimResult:
    """Traces of a simulation. Arrays with a run axis have shape (runs, …)."""

    settings: SimSettings
    controller: ControllerConfig
    t: np.ndarray                 # plant tick times (s)
    reference: np.ndarray         # raw reference at each tick (m)
    position: np.ndarray          # measured position (runs, ticks)
    applied_u: np.ndarray         # valve command applied at each tick (runs, ticks)
    command_t: np.ndarray         # controller period times (s)
    command_reference: np.ndarray  # raw reference at each period (m)
    command_u: np.ndarray         # commands sent (runs, periods)
    command_v: np.ndarray
    terms: dict[str, np.ndarray]  # p_term, i_term, d_term, reference_filtered (runs, periods)
    echo: np.ndarray              # sample each command answers (runs, periods), -1: none yet
    arrival_tick: np.ndarray      # tick at which the plant sees each command (runs, periods)
    rtt_s: np.ndarray             # RTT the plant measures per command, NaN if never arrived
    uplink_delay_s: np.ndarray    # injected per sample (runs, ticks)
    downlink_delay_s: np.ndarray  # injected per command (runs, periods)
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # velocity, pressure, spool

    @property
    def t0_s(self) -> float:
        """The time origin of what `hil sim` reports and plots: the first reference step, in
        seconds from the simulation's start (the start itself without a step), as `hil replay`
        counts from the recording's first reference step."""
        steps = find_steps(self.reference)
        return float(self.t[steps[0].start]) if steps else 0.0

    def metrics(self) -> dict[str, Any]:
        """`hil sim --json` metrics: flat for one run (with each step's own), distributions
        for several; times from the first reference step (`t0_s`)."""
        m = tracking_metrics(self.t - self.t0_s, self.reference, self.position, self.command_u)
        rtt = self.rtt_s
        origin = {"basis": "first reference step", "t0_from_start_s": self.t0_s}
        if self.settings.runs == 1:
            out: dict[str, Any] = {"time_origin": origin}
            out.update({k: _py(m[k][0]) for k in METRIC_NAMES})
            out["oscillations"] = int(m["oscillations"][0])
            out["per_step"] = [{k: scalar(np.ravel(v)[0]) for k, v in st.items()}
                               for st in m["per_step"]]
            r = rtt[0][np.isfinite(rtt[0])]
            out["unstable"] = bool(m["unstable"][0])
            out["rtt"] = {"mean_s": _py(r.mean()) if r.size else None,
                          "p99_s": _py(np.percentile(r, 99)) if r.size else None,
                          "n": int(r.size)}
            return out
        out = {"time_origin": origin, "runs": self.settings.runs,
               "unstable_fraction": float(np.mean(m["unstable"]))}
        for k in METRIC_NAMES:
            out[k] = distribution(m[k])
        finite = np.where(np.isfinite(rtt), rtt, np.nan)
        out["rtt"] = {"mean_s": distribution(np.nanmean(finite, axis=1)),
                      "p99_s": distribution(np.nanpercentile(finite, 99, axis=1))}
        return out


def _py(value: Any) -> Any:
    f = float(value)
    return None if not math.isfinite(f) else f


def latest_available(bins: np.ndarray, n_bins: int) -> np.ndarray:
    """For messages k = 0..m-1 that become available at bins[:, k], the newest message (largest
    k) available at each bin: shape (runs, n_bins), -1 where none has arrived yet."""
    runs, m = bins.shape
    newest = np.full(runs * n_bins, -1, dtype=np.int64)
    ok = (bins >= 0) & (bins < n_bins)
    run_idx, k_idx = np.nonzero(ok)
    np.maximum.at(newest, run_idx * n_bins + bins[ok], k_idx)
    return np.maximum.accumulate(newest.reshape(runs, n_bins), axis=1)


@dataclass
class _Setup:
    """What every simulation of a settings needs: the grids, the reference, the channel."""

    dt: float
    ts: float
    ratio: int
    n_ticks: int
    n_ctrl: int
    t: np.ndarray
    t_ctrl: np.ndarray
    reference: np.ndarray
    ref_ctrl: np.ndarray
    x0: float
    d_up: np.ndarray
    d_dn: np.ndarray


def _setup(controller: ControllerConfig, s: SimSettings, channel: Any,
           profile: Profile | None) -> _Setup:
    dt, ts = s.tick_s, controller.period_s
    ratio = round(ts / dt)
    if ratio < 1 or abs(ratio * dt - ts) > 1e-9:
        raise ConfigError(f"controller period {ts!r} s must be a multiple of the plant tick "
                          f"{dt!r} s")
    n_ticks = int(round(s.duration_s / dt))
    n_ctrl = (n_ticks + ratio - 1) // ratio
    runs = s.runs
    profile = profile if profile is not None else parse_profile(s.profile)
    t = np.arange(n_ticks) * dt
    t_ctrl = np.arange(n_ctrl) * ts
    reference = np.asarray(profile(t), dtype=float)
    ref_ctrl = np.asarray(profile(t_ctrl), dtype=float)
    if channel is None:
        rng = np.random.default_rng(s.seed)
        up_model, down_model = parse_delay(s.delay).scaled(s.delay_scale).split(
            s.uplink_fraction)
        if s.order == "fifo":
            # Delays an order-keeping link releases, with exactly the model's marginal at
            # these message times.
            d_up = make_process(up_model, "fifo", seed=rng).sample_path(t, runs=runs)
            d_dn = make_process(down_model, "fifo", seed=rng).sample_path(t_ctrl, runs=runs)
        else:
            d_up = np.asarray(up_model.sample(rng, (runs, n_ticks)), dtype=float)
            d_dn = np.asarray(down_model.sample(rng, (runs, n_ctrl)), dtype=float)
        d_up, d_dn = np.atleast_2d(d_up), np.atleast_2d(d_dn)
    else:
        d_up, d_dn = (np.asarray(c, dtype=float) for c in channel)
        if d_up.shape != (runs, n_ticks) or d_dn.shape != (runs, n_ctrl):
            raise ConfigError(f"channel delays must have shapes {(runs, n_ticks)} and "
                              f"{(runs, n_ctrl)}, got {d_up.shape} and {d_dn.shape}")
        if not (np.all(np.isfinite(d_up)) and np.all(np.isfinite(d_dn))
                and d_up.min(initial=0) >= 0 and d_dn.min(initial=0) >= 0):
            raise ConfigError("channel delays must be finite and >= 0")
    return _Setup(dt, ts, ratio, n_ticks, n_ctrl, t, t_ctrl, reference, ref_ctrl,
                  float(reference[0]), d_up, d_dn)


def simulate(controller: ControllerConfig, settings: SimSettings | None = None, *,
             params: HydraulicParams | None = None,
             linear_tf: tuple[list[float], list[float]] | None = None,
             channel: tuple[np.ndarray, np.ndarray] | None = None,
             profile: Profile | None = None, plant_model: Any = None) -> SimResult:
    """Run the closed loop, keeping every trajectory (the vectorised numpy path: the
    reference for `simulate_metrics`'s compiled one).

    Parameters
    ----------
    linear_tf : (num, den) of z → x, required for the linear plant.
    channel : (uplink, downlink) delays in s, shapes (runs, ticks) and (runs, periods), to
        replay a given delay sequence (e.g. a recording's) instead of drawing one.
    profile : a reference profile object to use instead of `settings.profile` (e.g. one
        rebuilt from a recording).
    plant_model : a plant to close the loop around instead of the built-in model: one run,
        `measure()` the position at the start of a tick and `step(u)` one tick (an
        `hil.plant.fmi.plant.FmuPlant`: `hil sim --driver fmu`). It starts where it starts; the
        reference's first value is not imposed on it.
    """
    s = settings or SimSettings()
    params = params or HydraulicParams.default()
    g = _setup(controller, s, channel, profile)
    dt, ts, ratio, n_ticks, n_ctrl = g.dt, g.ts, g.ratio, g.n_ticks, g.n_ctrl
    t, t_ctrl, reference, ref_ctrl, x0 = g.t, g.t_ctrl, g.reference, g.ref_ctrl, g.x0
    d_up, d_dn = g.d_up, g.d_dn
    runs = s.runs
    # Sample j reaches the controller in time for period c = ceil((j dt + d)/T).
    eps = 1e-9
    seen_at = np.ceil((t[None, :] + d_up) / ts - eps).astype(np.int64)
    echo = latest_available(seen_at, n_ctrl)
    arrival = np.ceil((t_ctrl[None, :] + d_dn) / dt - eps).astype(np.int64)
    applied = latest_available(arrival, n_ticks)
    rtt = np.where((echo >= 0) & (arrival < n_ticks), (arrival - echo) * dt, np.nan)

    # -- plant and law --------------------------------------------------------------------------
    if plant_model is not None:
        if runs != 1:
            raise ConfigError(f"an external plant model runs one loop, not {runs} runs")
        plant: Any = plant_model
    elif s.plant == "linear":
        if linear_tf is None:
            raise ConfigError("the linear plant needs its transfer function (linear_tf)")
        plant = LinearCylinder(*linear_tf, tick_s=dt, initial_position=x0,
                                    n=None if runs == 1 else runs)
        controller = controller.with_(overlap=0.0)  # the linear plant has no dead-zone
    else:
        plant = Cylinder(params, tick_s=dt, substeps=s.substeps, integrator=s.integrator,
                         initial_position=x0, n=None if runs == 1 else runs, seed=s.seed)
    law = TwoDofPid(controller)
    law.reset(np.full(runs, ref_ctrl[0]), np.full(runs, x0))

    position = np.empty((runs, n_ticks))
    applied_u = np.empty((runs, n_ticks))
    cmd_u = np.zeros((runs, n_ctrl))
    cmd_v = np.zeros((runs, n_ctrl))
    terms = {k: np.zeros((runs, n_ctrl)) for k in ("p_term", "i_term", "d_term",
                                                  "reference_filtered", "saturated")}
    rows = np.arange(runs)
    scalar = runs == 1
    last_echo = np.full(runs, -2)
    for i in range(n_ticks):
        position[:, i] = plant.measure()
        if i % ratio == 0:
            c = i // ratio
            j = echo[:, c]
            y = np.where(j >= 0, position[rows, np.maximum(j, 0)], x0)
            out = law.update(ref_ctrl[c], y, fresh=j != last_echo)
            last_echo = j
            cmd_u[:, c], cmd_v[:, c] = out.u, out.v
            terms["p_term"][:, c], terms["i_term"][:, c] = out.p_term, out.i_term
            terms["d_term"][:, c] = out.d_term
            terms["reference_filtered"][:, c] = out.reference_filtered
            terms["saturated"][:, c] = out.saturated
        a = applied[:, i]
        u = np.where(a >= 0, cmd_u[rows, np.maximum(a, 0)], 0.0)
        applied_u[:, i] = u
        plant.step(float(u[0]) if scalar else u)
    return SimResult(s, controller, t, reference, position, applied_u, t_ctrl, ref_ctrl, cmd_u,
                     cmd_v, terms, echo, arrival, rtt, d_up, d_dn)


def simulate_metrics(controller: ControllerConfig, settings: SimSettings | None = None, *,
                     params: HydraulicParams | None = None,
                     linear_tf: tuple[list[float], list[float]] | None = None,
                     channel: tuple[np.ndarray, np.ndarray] | None = None,
                     profile: Profile | None = None, engine: str = "compiled"
                     ) -> dict[str, np.ndarray]:
    """Per-run metrics of the closed loop (`hil.sim.kernel.METRICS`, one array each), without
    keeping trajectories: what a Monte Carlo or a campaign needs.

    `engine="compiled"` runs `hil.sim.kernel` (numba, all cores); `"numpy"` runs `simulate`
    and its `tracking_metrics` (the reference; tests hold the two equal)."""
    from hil.sim import kernel as sim_kernel

    s = settings or SimSettings()
    params = params or HydraulicParams.default()
    if engine not in ("compiled", "numpy"):
        raise ConfigError(f"engine must be 'compiled' or 'numpy', got {engine!r}")
    if engine == "numpy" or not sim_kernel.available() or (
            s.plant == "nonlinear" and (s.integrator != "semi-implicit"
                                        or params.sensor_noise_std > 0)):
        return _numpy_metrics(simulate(controller, s, params=params, linear_tf=linear_tf,
                                       channel=channel, profile=profile))
    g = _setup(controller, s, channel, profile)
    linear = s.plant == "linear"
    if linear:
        if linear_tf is None:
            raise ConfigError("the linear plant needs its transfer function (linear_tf)")
        lin = LinearCylinder(*linear_tf, tick_s=g.dt, initial_position=g.x0)
        lin_a, lin_b, lin_c = lin.ad, lin.bd, lin.cd
        controller = controller.with_(overlap=0.0)  # the linear plant has no dead-zone
        pp, resolution = np.zeros(14), 0.0
    else:
        cyl = Cylinder(params, tick_s=g.dt, substeps=s.substeps, compiled=False)
        pp, resolution = cyl.kernel_params(), params.sensor_resolution
        lin_a, lin_b, lin_c = np.zeros((1, 1)), np.zeros(1), np.zeros(1)
    law, fsp, fn = TwoDofPid(controller).coefficients()
    seg = np.array([[x.start, x.stop, x.before, x.after] for x in find_steps(g.reference)],
                   dtype=float).reshape(-1, 4)
    runs = g.d_up.shape[0]
    metrics = np.empty((runs, len(sim_kernel.METRICS)))
    dummy = np.zeros((1, 1))
    sim_kernel._all(np.ascontiguousarray(g.d_up), np.ascontiguousarray(g.d_dn), g.dt, g.ts,
                    g.ratio, g.ref_ctrl, g.reference, g.x0, linear, pp, s.substeps,
                    resolution, lin_a, lin_b, lin_c, law, fsp, fn, seg, metrics, False,
                    dummy, dummy, dummy)
    out = {name: metrics[:, k] for k, name in enumerate(sim_kernel.METRICS)}
    out["unstable"] = out["unstable"] != 0.0
    out["undamped"] = out["undamped"] != 0.0
    return out


def _numpy_metrics(result: SimResult) -> dict[str, np.ndarray]:
    m = tracking_metrics(result.t, result.reference, result.position, result.command_u)
    rtt = result.rtt_s
    out = {k: np.asarray(m[k], dtype=float) for k in METRIC_NAMES}
    out["unstable"] = np.asarray(m["unstable"], dtype=bool)
    out["undamped"] = np.asarray(m["undamped"], dtype=bool)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out["rtt_mean_s"] = np.nanmean(rtt, axis=1)
            out["rtt_p99_s"] = np.nanpercentile(rtt, 99, axis=1)
    return out


def channel_tables(settings: SimSettings, period_s: float) -> tuple[tuple, tuple, bool, bool,
                                                                    bool]:
    """The inverse-CDF tables (uplink, downlink) a seeded run draws its channel from, for
    `simulate_seeded`: the settings' round-trip model split over the two directions, each
    direction order-keeping (`order="fifo"`) or not."""
    from hil.channel import TraceDelay
    from hil.sim import kernel as sim_kernel

    up_model, down_model = parse_delay(settings.delay).scaled(settings.delay_scale).split(
        settings.uplink_fraction)
    fifo = settings.order == "fifo"
    discrete = any(isinstance(m, TraceDelay) or m.quantum > 0 for m in (up_model, down_model))
    if fifo and discrete:
        raise ConfigError(f"order fifo needs a continuous delay model, not {settings.delay!r} "
                          f"(a trace or a quantised one): use order independent")
    up = sim_kernel.delay_tables(up_model, settings.tick_s, fifo)
    down = sim_kernel.delay_tables(down_model, period_s, fifo)
    return up, down, fifo, fifo, discrete


def draw_channel(tables: tuple, seeds: np.ndarray, n_ticks: int, n_ctrl: int, dt: float,
                 ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The channel `simulate_seeded` draws, in numpy: run r's delays from
    `np.random.RandomState(seeds[r])`, the uplink's n_ticks uniforms first, then the
    downlink's (numba's generator is the same Mersenne Twister). The reference of the
    compiled draws; tests hold them equal."""
    up, down, up_fifo, down_fifo, step = tables
    runs = len(seeds)
    d_up, d_dn = np.empty((runs, n_ticks)), np.empty((runs, n_ctrl))

    def draw(u: np.ndarray, x: np.ndarray, tail_u: np.ndarray, tail_x: np.ndarray,
             discrete: bool) -> np.ndarray:
        # hil.sim.kernel._draw, vectorised
        n = len(x) - 1
        f = u * n
        k = f.astype(np.int64)
        body = k < n - 1
        kk = np.minimum(k, n - 2)
        if discrete:
            inner = np.where(f > kk, x[kk + 1], x[kk])
            i = np.minimum(np.searchsorted(tail_u, u), len(tail_x) - 1)
            outer = tail_x[i]
        else:
            inner = x[kk] + (f - kk) * (x[kk + 1] - x[kk])
            outer = np.interp(u, tail_u, tail_x)
        return np.where(body, inner, outer)

    def path(u: np.ndarray, table: tuple, fifo: bool, gap: float) -> np.ndarray:
        g_x, g_u, g_tail, f_x, f_u, f_tail = table
        first = draw(u, g_x, g_u, g_tail, step)
        if not fifo:
            return first
        m = draw(u, f_x, f_u, f_tail, False)
        m[0] = first[0]
        # e_k = max(e_{k-1} - gap, M_k), step by step as the kernel does (a cumulative max of
        # M_j + j gap would round differently)
        e = np.empty(len(u))
        prev = 0.0
        for i in range(len(u)):
            prev = m[i] if i == 0 else max(prev - gap, m[i])
            e[i] = prev
        return e

    for r, seed in enumerate(seeds):
        rs = np.random.RandomState(int(seed))
        d_up[r] = path(rs.random_sample(n_ticks), up, up_fifo, dt)
        d_dn[r] = path(rs.random_sample(n_ctrl), down, down_fifo, ts)
    return d_up, d_dn


def simulate_seeded(controller: ControllerConfig, settings: SimSettings, seeds: np.ndarray, *,
                    params: HydraulicParams | None = None,
                    linear_tf: tuple[list[float], list[float]] | None = None,
                    profile: Profile | None = None, tables: tuple | None = None
                    ) -> dict[str, np.ndarray]:
    """Per-run metrics of len(seeds) runs, each drawing its own channel from its seed inside
    the compiled kernel: no channel array is kept, and a run's result depends on its seed
    alone, not on how runs are split over threads, processes or machines (campaigns)."""
    from hil.sim import kernel as sim_kernel
    params = params or HydraulicParams.default()
    dt, ts = settings.tick_s, controller.period_s
    ratio = round(ts / dt)
    if ratio < 1 or abs(ratio * dt - ts) > 1e-9:
        raise ConfigError(f"controller period {ts!r} s must be a multiple of the plant tick "
                          f"{dt!r} s")
    n_ticks = int(round(settings.duration_s / dt))
    n_ctrl = (n_ticks + ratio - 1) // ratio
    prof = profile if profile is not None else parse_profile(settings.profile)
    t, t_ctrl = np.arange(n_ticks) * dt, np.arange(n_ctrl) * ts
    reference = np.asarray(prof(t), dtype=float)
    ref_ctrl = np.asarray(prof(t_ctrl), dtype=float)
    x0 = float(reference[0])
    tables = tables if tables is not None else channel_tables(settings, ts)
    up, down, up_fifo, down_fifo, step = tables
    linear = settings.plant == "linear"
    if linear:
        if linear_tf is None:
            raise ConfigError("the linear plant needs its transfer function (linear_tf)")
        lin = LinearCylinder(*linear_tf, tick_s=dt, initial_position=x0)
        lin_a, lin_b, lin_c = lin.ad, lin.bd, lin.cd
        controller = controller.with_(overlap=0.0)
        pp, resolution = np.zeros(14), 0.0
    else:
        if settings.integrator != "semi-implicit" or params.sensor_noise_std > 0:
            raise ConfigError("seeded runs need the semi-implicit integrator and no sensor "
                              "noise")
        cyl = Cylinder(params, tick_s=dt, substeps=settings.substeps, compiled=False)
        pp, resolution = cyl.kernel_params(), params.sensor_resolution
        lin_a, lin_b, lin_c = np.zeros((1, 1)), np.zeros(1), np.zeros(1)
    law, fsp, fn = TwoDofPid(controller).coefficients()
    seg = np.array([[x.start, x.stop, x.before, x.after] for x in find_steps(reference)],
                   dtype=float).reshape(-1, 4)
    seeds = np.asarray(seeds, dtype=np.int64)
    metrics = np.empty((len(seeds), len(sim_kernel.METRICS)))
    sim_kernel._all_sampled(seeds, n_ticks, n_ctrl, up, down, up_fifo, down_fifo, step, dt, ts,
                            ratio, ref_ctrl, reference, x0, linear, pp, settings.substeps,
                            resolution, lin_a, lin_b, lin_c, law, fsp, fn, seg, metrics)
    out = {name: metrics[:, k] for k, name in enumerate(sim_kernel.METRICS)}
    out["unstable"] = out["unstable"] != 0.0
    out["undamped"] = out["undamped"] != 0.0
    return out
