"""The offline model re-run with a session's recorded reference and delays (`hil replay
--resim`), and the plant model replayed on the recorded valve commands."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.analysis.load import RecordedSession, reference_series
from hil.analysis.refit import controller_config
from hil.core.errors import RecordingError
from hil.law.profiles import Profile
from hil.recording.read import TopicTable

#: A dropped frame in the resimulation: a delay long enough never to arrive.
NEVER_S = 1e6


@dataclass(frozen=True, eq=False)
class HeldProfile(Profile):
    """A recorded reference: each sample held until the next (zero-order hold), the first one
    before it. Not a spec string: `spec` only names it."""

    times: np.ndarray
    positions: np.ndarray
    name: str = "recorded"

    @property
    def spec(self) -> str:
        return f"held:{self.name}"

    def _eval(self, t: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self.times, t, side="right") - 1
        return self.positions[np.maximum(idx, 0)]

    def bounds(self) -> tuple[float, float]:
        return float(self.positions.min()), float(self.positions.max())


def _sim_settings(s: RecordedSession) -> dict[str, Any]:
    """tick_s, seed, plant, integrator, substeps from the session metadata: `hil sim --record`
    stores its SimSettings, the nodes their session configuration."""
    meta = s.metadata.get("session", {})
    out: dict[str, Any] = {}
    if isinstance(meta.get("settings"), dict):
        out = {k: v for k, v in meta["settings"].items()
               if k in ("tick_s", "seed", "plant", "integrator", "substeps")}
    else:
        plant = meta.get("plant") if isinstance(meta.get("plant"), dict) else {}
        sess = meta.get("session") if isinstance(meta.get("session"), dict) else {}
        out = {k: plant[k] for k in ("tick_s", "integrator", "substeps") if k in plant}
        if "seed" in sess:
            out["seed"] = sess["seed"]
    return out


def _by_seq(values: np.ndarray, seq: np.ndarray, n: int) -> np.ndarray:
    """values[k] placed at index seq[k] − 1 (1-based sequence numbers) of an array of n."""
    out = np.full(n, np.nan)
    ok = (seq >= 1) & (seq <= n)
    out[seq[ok] - 1] = values[ok]
    return out


def resimulate(s: RecordedSession, params: Any = None,
               warnings: list[str] | None = None) -> dict[str, Any]:
    """Run `hil.sim.engine.simulate` with the recorded controller configuration, reference and delay
    sequence, and compare its position with the recorded one (model fidelity).

    Raises
    ------
    HilError
        If a topic or metadata record it needs is missing.
    """
    from hil.sim.engine import SimSettings, simulate

    warnings = [] if warnings is None else warnings
    state, netem = s.table("/plant/state"), s.table("/netem/delay")
    design = s.metadata.get("design")
    missing = [name for name, v in (("/plant/state", state), ("/netem/delay", netem),
                                    ("metadata 'design'", design)) if v is None]
    reference = reference_series(s, [])
    if reference is None:
        missing.append("/controller/reference")
    if missing:
        raise RecordingError(f"cannot resimulate: the recording has no {', '.join(missing)}")
    assert state is not None and netem is not None and design is not None
    controller = controller_config(design)
    given = _sim_settings(s)
    seq = np.asarray(state["seq"], dtype=np.int64)
    if "tick_s" not in given:
        given["tick_s"] = float(np.median(np.diff(state.publish_time_ns))) * 1e-9
        warnings.append(f"resimulation: no tick in the session metadata, using the median "
                        f"sample interval {given['tick_s']:.6g} s")
    tick = float(given["tick_s"])
    ratio = round(controller.period_s / tick)
    # The simulation starts with the controller's first period (the nodes may start apart:
    # the plant idles until commands come) and ends with its last.
    ref_t, ref_v = reference
    cmd = s.table("/controller/command")
    ctrl_t = cmd.publish_time_ns if cmd is not None else ref_t
    # Where the controller's first and last periods fall among the plant's ticks: by the
    # plant's stamps, since a late plant (overruns) is behind its nominal tick times.
    at = np.minimum(np.searchsorted(state.publish_time_ns, [ctrl_t.min(), ctrl_t.max()]),
                    len(seq) - 1)
    offset = int(seq[at[0]]) - 1
    n_ticks = min(int(seq.max()) - offset, int(seq[at[1]]) - offset + ratio)
    if n_ticks < ratio:
        raise RecordingError("cannot resimulate: the plant recorded less than one controller "
                             "period while the controller ran")
    n_ctrl = (n_ticks + ratio - 1) // ratio

    # The channel: uplink frame_seq = the sample's seq (sample k at tick k-1), downlink
    # frame_seq = the command's seq; a dropped frame never arrives.
    direction = netem["direction"]
    frame_seq = np.asarray(netem["frame_seq"], dtype=np.int64)
    delay = np.where(np.asarray(netem["dropped"], dtype=bool), NEVER_S,
                     np.asarray(netem["delay_s"], dtype=float))
    channel = []
    for name, n, shift in (("uplink", n_ticks, offset), ("downlink", n_ctrl, 0)):
        sel = direction == name
        d = _by_seq(delay[sel], frame_seq[sel] - shift, n)
        gap = ~np.isfinite(d)
        if gap.all():
            raise RecordingError(f"cannot resimulate: /netem/delay has no {name} frames")
        if gap.any():
            fill = float(np.median(d[~gap]))
            warnings.append(f"resimulation: {int(gap.sum())} of {n} {name} delays not "
                            f"recorded, set to the median {fill:.6g} s")
            d[gap] = fill
        channel.append(d[None, :])

    # The reference on the simulation's period grid, from its first period.
    period = controller.period_s
    times = np.round((ref_t - int(ctrl_t.min())) * 1e-9 / period) * period
    times, first = np.unique(times, return_index=True)
    profile = HeldProfile(times, ref_v[first], name=f"{len(times)} recorded samples")

    kind = str(given.get("plant", "nonlinear"))
    settings = SimSettings(
        duration_s=n_ticks * tick, tick_s=tick, seed=int(given.get("seed", 0)), runs=1,
        plant=kind,  # type: ignore[arg-type]
        integrator=str(given.get("integrator", "semi-implicit")),
        substeps=int(given.get("substeps", 10)))
    tf = None
    if kind == "linear":
        from hil.plant.linearize import linearize
        from hil.plant.params import HydraulicParams

        lin = linearize(params or HydraulicParams.default())
        tf = (lin.num, lin.den)
    result = simulate(controller, settings, params=params, linear_tf=tf,
                      channel=(channel[0], channel[1]), profile=profile)
    recorded = _by_seq(np.asarray(state["position_m"], dtype=float), seq - offset, n_ticks)
    err = result.position[0] - recorded
    err = err[np.isfinite(err)]
    out: dict[str, Any] = {
        # where the resimulation starts (the controller's first period), from t = 0
        "ticks": int(err.size), "periods": n_ctrl,
        "start_s": (int(state.publish_time_ns[at[0]]) - s.t0_ns) * 1e-9,
        "position_error_max_m": float(np.abs(err).max()) if err.size else None,
        "position_error_rms_m": float(np.sqrt(np.mean(err**2))) if err.size else None,
        "settings": {"tick_s": tick, "seed": settings.seed, "plant": kind,
                     "integrator": settings.integrator, "substeps": settings.substeps}}
    if cmd is not None and "u" in cmd.columns:
        cseq = np.asarray(cmd["seq"], dtype=np.int64)
        du = result.command_u[0] - _by_seq(np.asarray(cmd["u"], dtype=float), cseq, n_ctrl)
        du = du[np.isfinite(du)]
        out["command_error_max"] = float(np.abs(du).max()) if du.size else None
    if kind == "nonlinear" and "valve_applied" in state.columns:
        out["plant_replay"] = _plant_replay(state, params, settings)
    return out


def _plant_replay(state: TopicTable, params: Any, settings: Any) -> dict[str, Any]:
    """The model alone: driven tick by tick with the valve commands the plant recorded, from
    the plant's first tick (at rest), against the positions it recorded. What remains is the
    model's own error against the plant (none for the simulated cylinder, which is the same
    model; a real target's model mismatch otherwise), apart from every timing of the loop."""
    from hil.plant.model import Cylinder
    from hil.plant.params import HydraulicParams

    seq = np.asarray(state["seq"], dtype=np.int64)
    u = np.asarray(state["valve_applied"], dtype=float)
    x = np.asarray(state["position_m"], dtype=float)
    if seq[0] != 1 or np.any(np.diff(seq) != 1):
        return {"skipped": "the recording does not hold every tick from the first"}
    cyl = Cylinder(params or HydraulicParams.default(), tick_s=settings.tick_s,
                   substeps=settings.substeps, integrator=settings.integrator,
                   initial_position=float(x[0]), seed=settings.seed)
    model = np.empty(len(x))
    for k in range(len(x)):
        model[k] = cyl.measure()
        cyl.step(u[k])
    err = model - x
    return {"ticks": len(x), "position_error_max_m": float(np.abs(err).max()),
            "position_error_rms_m": float(np.sqrt(np.mean(err ** 2)))}
