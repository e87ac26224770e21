"""`hil sim`: the closed loop offline, one run or a vectorised Monte Carlo."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from hil.core.errors import ConfigError
from hil.law.pid2dof import ControllerConfig
from hil.plant.params import HydraulicParams
from hil.session.config import load_session, setpoint_weight
from hil.sim.engine import SimResult, SimSettings, simulate


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sim", help="simulate the closed loop offline (no sockets, no sleeping)",
                       description=__doc__)
    p.add_argument("--config", help="session TOML")
    p.add_argument("--design", help="controller configuration from `hil design --out`")
    p.add_argument("--params", help="HydraulicParams TOML")
    p.add_argument("--duration", type=float, help="simulated seconds (default 6)")
    p.add_argument("--delay", help="round-trip delay model spec (docs/delay-models.md)")
    p.add_argument("--delay-scale", type=float, default=1.0, help="multiply every delay")
    p.add_argument("--split", help="how the RTT is shared: rtt (all on the command, as netem "
                                   "does; the default) or the uplink's share in [0, 1]")
    p.add_argument("--seed", type=int)
    p.add_argument("--period", type=float, help="controller period (s)")
    p.add_argument("--scenario", help="one of the paper's experiments: paper-ethernet, "
                                      "paper-wifi, paper-wifi-fsp (docs/scenarios.md)")
    p.add_argument("--b", type=float, help="set-point weight (overrides the design)")
    p.add_argument("--no-fsp", action="store_true", help="no set-point filter")
    p.add_argument("--no-antiwindup", action="store_true")
    p.add_argument("--profile", help="reference profile spec")
    p.add_argument("--runs", type=int, default=1, help="Monte Carlo runs, vectorised")
    p.add_argument("--plant", choices=["nonlinear", "linear"], default="nonlinear")
    p.add_argument("--driver", choices=["sim", "fmu"],
                   help="sim: the built-in model (default); fmu: a co-simulation FMU "
                        "(--fmu, --fmu-map; docs/fmi.md), one run")
    p.add_argument("--fmu", help="the FMU of --driver fmu")
    p.add_argument("--fmu-map", help="the FMU map TOML of --driver fmu")
    p.add_argument("--order", choices=["fifo", "independent"], default="fifo",
                   help="fifo: each direction keeps message order (TCP, default); "
                        "independent: messages overtake each other (zenoh)")
    p.add_argument("--sweep-delay-scale", metavar="LIST",
                   help="comma-separated delay scales: report the unstable fraction of --runs "
                        "runs at each, and the boundary next to the design's delay margin")
    p.add_argument("--json", action="store_true", help="print metrics as one JSON object")
    p.add_argument("--plot", metavar="FILE", help="PNG in the style of the paper's Figs. 8-10")
    p.add_argument("--record", metavar="FILE",
                   help="MCAP recording with the topics the real nodes write (run 0)")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> tuple[ControllerConfig, SimSettings,
                                                          HydraulicParams]:
    session = load_session(args.config, overrides={
        "session.seed": args.seed, "netem.delay": args.delay,
        "netem.split": args.split, "controller.period_s": args.period,
        "controller.profile": args.profile, "controller.design": args.design,
        "plant.params": args.params, "session.scenario": args.scenario,
        "plant.driver": getattr(args, "driver", None), "plant.fmu": getattr(args, "fmu", None),
        "plant.fmu_map": getattr(args, "fmu_map", None),
    })
    args.session = session
    controller = ControllerConfig.load(
        session.path("controller.design"), period_s=session["controller.period_s"],
        b=args.b if args.b is not None else setpoint_weight(session),
        setpoint_filter=False if args.no_fsp else session["controller.setpoint_filter"],
        antiwindup=False if args.no_antiwindup else session["controller.antiwindup"])
    params = HydraulicParams.load(session.path("plant.params"))
    duration = args.duration if args.duration is not None else (
        session["session.duration_s"] if args.config else 6.0)
    settings = SimSettings(
        duration_s=duration, tick_s=session["plant.tick_s"], delay=session["netem.delay"],
        delay_scale=args.delay_scale, split=session["netem.split"],
        seed=session["session.seed"], runs=args.runs, profile=session["controller.profile"],
        plant=args.plant, order=args.order, integrator=session["plant.integrator"],
        substeps=session["plant.substeps"])
    return controller, settings, params


def linear_tf(params: HydraulicParams) -> tuple[list[float], list[float]]:
    """x/z of the linearised plant (paper eq. 10 without the delay: the channel adds it)."""
    from hil.plant.linearize import linearize

    lin = linearize(params)
    return lin.num, lin.den


def run(args: argparse.Namespace) -> int:
    controller, settings, params = settings_from_args(args)
    tf = linear_tf(params) if settings.plant == "linear" else None
    fmu = _fmu_plant(args, settings)
    if args.sweep_delay_scale:
        return _sweep(args, controller, settings, params, tf)
    t0 = time.perf_counter()
    try:
        result = simulate(controller, settings, params=params, linear_tf=tf, plant_model=fmu)
    finally:
        if fmu is not None:
            fmu.close()
    elapsed = time.perf_counter() - t0
    metrics = result.metrics()
    metrics["wall_time_s"] = elapsed
    metrics["real_time_factor"] = settings.duration_s * settings.runs / elapsed
    if fmu is not None:
        metrics["fmu"] = fmu.describe() | fmu.counters()
    if args.plot:
        _plot(result, args.plot, metrics, args.scenario)
    if args.record:
        from hil.sim.record import record_sim

        record_sim(result, args.record, metadata={
            "session": {"source": "hil sim", "settings": vars(settings),
                        "profile": settings.profile, "delay": settings.delay},
            **({"driver": fmu.describe()} if fmu is not None else {}),
            "design": controller.to_dict()})
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        _print_summary(metrics, settings)
    return 0


def _fmu_plant(args: argparse.Namespace, settings: SimSettings) -> Any:
    """The FMU plant of `--driver fmu` (None for the built-in model), checked before the run."""
    session = args.session
    driver = session["plant.driver"]
    if driver != "fmu":
        if driver != "sim":  # a session file's own driver (a rig): offline there is none
            import logging

            logging.getLogger(__name__).warning(
                "%s is %r: hil sim runs the built-in model instead (or --driver fmu)",
                session.where("plant.driver"), driver)
        return None
    if settings.plant != "nonlinear" or settings.runs != 1 or args.sweep_delay_scale:
        raise ConfigError("--driver fmu runs one loop around the FMU: no --plant linear, "
                          "--runs or --sweep-delay-scale")
    fmu, fmu_map = session.path("plant.fmu"), session.path("plant.fmu_map")
    if fmu is None or fmu_map is None:
        raise ConfigError("--driver fmu needs --fmu FILE.fmu and --fmu-map MAP.toml")
    from hil.plant.fmi.plant import FmuPlant

    return FmuPlant(fmu, fmu_map, tick_s=settings.tick_s)


def response_figure(result: SimResult, metrics: dict[str, Any] | None = None,
                    scenario: str | None = None) -> Any:
    """Run 0 as `hil.analysis.plots.response_figure` draws it: every time from the first reference
    step
    (`SimResult.t0_s`), the per-step metrics of `SimResult.metrics` marked, F_sp·x_ref only when
    the law filtered the reference."""
    from dataclasses import asdict

    from hil.analysis.plots import controller_line
    from hil.analysis.plots import response_figure as figure
    from hil.channel import PAPER_TAU_MAX_S

    metrics = result.metrics() if metrics is None else metrics
    t0 = result.t0_s
    rtt = result.rtt_s[0]
    ok = np.isfinite(rtt)
    arrival_t = result.arrival_tick[0][ok] * result.settings.tick_s - t0
    c = result.controller
    fsp = c.setpoint_filter and c.tau_sp > 0
    st = result.settings
    name = f"scenario {scenario}, " if scenario else ""
    return figure(
        result.t - t0, result.reference, result.position[0],
        steps=metrics.get("per_step") or [],
        filtered_t=result.command_t - t0 if fsp else None,
        filtered_reference=result.terms["reference_filtered"][0] if fsp else None,
        u_t=result.command_t - t0, u=result.command_u[0], rtt_t=arrival_t, rtt_s=rtt[ok],
        tau_max_s=PAPER_TAU_MAX_S,
        title=f"hil sim ({name}{st.plant} plant, seed {st.seed}, {st.order} link)\n"
              f"RTT {st.delay}{f' ×{st.delay_scale:g}' if st.delay_scale != 1 else ''};  "
              f"{controller_line(asdict(c))}")


def _plot(result: SimResult, path: str, metrics: dict[str, Any],
          scenario: str | None = None) -> None:
    from hil.core.figures import save

    save(response_figure(result, metrics, scenario), path)


def _print_summary(metrics: dict[str, Any], settings: SimSettings) -> None:
    from rich.console import Console
    from rich.table import Table

    from hil.analysis.tables import fmt, percent, step_table, tracking_summary

    console = Console()
    console.print(f"[bold]hil sim[/bold]: {settings.runs} run(s) of {settings.duration_s:g} s, "
                  f"delay {settings.delay} ×{settings.delay_scale:g}, {settings.plant} plant; "
                  f"t = 0 s at the first reference step "
                  f"({metrics['time_origin']['t0_from_start_s']:g} s into the run)")
    if settings.runs == 1:
        console.print(step_table(metrics, "tracking"))
        console.print(tracking_summary(metrics))
        rtt = metrics["rtt"]
        console.print(f"RTT: n {rtt['n']}, mean {fmt(rtt['mean_s'], 1e3)} ms, p99 "
                      f"{fmt(rtt['p99_s'], 1e3)} ms")
    else:
        table = Table(title=f"{settings.runs} runs: the spread of each metric")
        for col in ("metric", "mean", "p50", "p95", "max"):
            table.add_column(col, justify="right", overflow="fold")
        for key in ("overshoot", "rise_time_s", "settling_time_5_s", "settling_time_2_s",
                    "steady_state_error_m", "iae", "u_peak"):
            d = metrics[key]
            show = percent if key == "overshoot" else fmt
            table.add_row(key, *(show(d.get(k)) for k in ("mean", "p50", "p95", "max")))
        console.print(table)
        console.print(f"unstable: {percent(metrics['unstable_fraction'])} of the runs")
    console.print(f"{metrics['wall_time_s']:.2f} s of computing, "
                  f"{metrics['real_time_factor']:.3g}× real time")


def _sweep(args: argparse.Namespace, controller: ControllerConfig, settings: SimSettings,
           params: HydraulicParams, tf: Any) -> int:
    from dataclasses import replace

    try:
        scales = [float(x) for x in args.sweep_delay_scale.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--sweep-delay-scale takes numbers, got "
                          f"{args.sweep_delay_scale!r}") from None
    rows = []
    for scale in scales:
        result = simulate(controller, replace(settings, delay_scale=scale), params=params,
                          linear_tf=tf)
        m = result.metrics()
        finite = result.rtt_s[np.isfinite(result.rtt_s)]
        unstable = m["unstable_fraction"] if settings.runs > 1 else float(m["unstable"])
        rows.append({"delay_scale": scale, "rtt_mean_s": float(finite.mean()),
                     "rtt_p99_s": float(np.percentile(finite, 99)),
                     "unstable_fraction": unstable})
    boundary = next((r for r in rows if r["unstable_fraction"] >= 0.5), None)
    out: dict[str, Any] = {"sweep": rows, "boundary": boundary,
                           "design_delay_margin": _design_margins(controller, params)}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for r in rows:
            print(f"scale {r['delay_scale']:5.2f}  RTT mean {r['rtt_mean_s'] * 1e3:6.1f} ms  "
                  f"p99 {r['rtt_p99_s'] * 1e3:6.1f} ms  unstable {r['unstable_fraction']:.0%}")
        b = boundary
        print("boundary (half of the runs unstable): "
              + (f"scale {b['delay_scale']:g}, RTT mean {b['rtt_mean_s'] * 1e3:.1f} ms"
                 if b else "not reached"))
        print(f"design: {out['design_delay_margin']}")
    return 0


def _design_margins(controller: ControllerConfig, params: HydraulicParams) -> dict[str, Any]:
    """The continuous design's delay margins for the same gains and filter, over the gain
    range of the linearisation (for the sweep report)."""
    from hil.design.loop import Loop
    from hil.design.margins import compute_margins
    from hil.design.plant import DelayedPlant
    from hil.plant.linearize import linearize

    lin = linearize(params)
    loop = Loop(DelayedPlant(tuple(lin.num), tuple(lin.den), 0.0), controller.kp,
                controller.ki, controller.kd, filter_omega0=controller.omega0,
                filter_n=int(controller.n), derivative_tf=controller.derivative_tf)
    m = compute_margins(loop, gain_range=(lin.k_ratio_min, lin.k_ratio_max))
    return {"delay_margin_s": m.delay_margin_s,
            "delay_margin_worst_gain_s": m.delay_margin_worst_gain_s, "worst_gain": m.worst_gain}
