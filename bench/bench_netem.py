"""The netem shim between the real plant_node and controller_node processes, over TCP and zenoh.

For each transport, in one run of this script:

1. default model (`DEFAULT_DELAY_SPEC`) through the shim with the controller answering every
   sample (2,000 round trips/s), then 2. the same netem configuration with the controller in
   periodic mode (one command per 10 ms): netem is told nothing about the controller, its
   fifo process (tcp) follows the commands' own echo stamps. For each: the KS distance of the
   RTTs the plant measured (its /link/rtt topic) from the model's CDF (also over the first
   10,000), next to the median a perfect sampler shows at that count (tcp: the exact in-order
   path fed the run's own anchors; zenoh: independent draws), also as the plant would measure
   it on its 0.5 ms tick; per command, the plant's RTT minus netem's draw; and the shim's
   release error (actual - scheduled release, from its /netem/delay topic). At least 10,000
   round trips each by default (the periodic session takes 100 s for that);
3. `const:0` through the shim and 4. a direct plant <-> controller connection (every-sample):
   the shim's own added latency (RTT medians and means, ratio and difference).

    .venv/bin/python bench/bench_netem.py [--transport tcp zenoh] [--quick]
        [--every-sample-seconds 12] [--periodic-seconds 105] [--seconds 5]

About 5 minutes for both transports (--quick: a short smoke run of ~1 minute, far fewer
round trips), plus 3 s measuring how late a sleeping real-time thread wakes on this host (the
floor of any release error). Prints the load average beside every session, one line per
transport and mode, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats

from hil.channel import DEFAULT_DELAY_SPEC, parse_delay
from hil.link import free_tcp_port
from hil.recording.read import read_tables

WARMUP_S = 1.0  # the first second of round trips (the controller process starting) is left out


def _ep(transport: str, port: int) -> str:
    return f"127.0.0.1:{port}" if transport == "tcp" else f"tcp/127.0.0.1:{port}"


def _wait_port(port: int, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"nothing listens on port {port}")


def _stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"{proc.args} exited {proc.returncode}: {err[-2000:]}")
    return out


def realtime_prefix(priority: int = 30) -> list[str]:
    """``chrt -f PRIORITY`` when this host permits SCHED_FIFO, else nothing.

    The bench runs the plant and the controller under it: on this 2-core host they share the
    CPUs with netem and with other work, while in the paper each is its own computer; without
    it the controller's and zenoh's ordinary threads wait for a CPU for milliseconds, and a
    command that reaches netem after its release time makes the RTT longer than the draw.
    The plant's loop still raises itself to 50, netem to 40.
    """
    chrt = shutil.which("chrt")
    if chrt and subprocess.run([chrt, "-f", str(priority), "true"],
                               capture_output=True).returncode == 0:
        return [chrt, "-f", str(priority)]
    return []


RT = realtime_prefix()


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def session(tmp: Path, transport: str, delay: str | None, seconds: float,
            mode: str = "every-sample", netem_args: tuple[str, ...] = ()) -> dict:
    """One session; `delay` None means a direct connection (no shim). netem's arguments are
    the same whatever the controller's `mode`."""
    py = [*RT, sys.executable, "-m"]
    p_plant, p_netem = free_tcp_port(), free_tcp_port()
    tag = f"bench/netem{p_plant}"
    plant_prefix = ["--prefix", f"{tag}/plant"] if transport == "zenoh" else []
    ctrl_prefix = (["--prefix", f"{tag}/controller" if delay is not None else f"{tag}/plant"]
                   if transport == "zenoh" else [])
    plant = subprocess.Popen(
        py + ["plant_node", "--transport", transport, "--listen", _ep(transport, p_plant),
              "--duration", "0", "--record", str(tmp / "plant.mcap"),
              *plant_prefix], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    netem = None
    try:
        _wait_port(p_plant)
        target = p_plant
        if delay is not None:
            netem = subprocess.Popen(
                py + ["netem", "--transport", transport, "--listen", _ep(transport, p_netem),
                      "--connect", _ep(transport, p_plant), "--duration", "0", "--seed", "1",
                      "--record", str(tmp / "netem.mcap"), "--delay", delay,
                      "--plant-prefix", f"{tag}/plant", "--controller-prefix",
                      f"{tag}/controller", *netem_args],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            _wait_port(p_netem)
            target = p_netem
        ctrl = subprocess.run(
            py + ["controller_node", "--transport", transport, "--connect",
                  _ep(transport, target), "--duration", str(seconds), "--mode", mode,
                  *ctrl_prefix], capture_output=True, text=True, timeout=seconds + 60)
        if ctrl.returncode != 0:
            raise RuntimeError(f"controller exited {ctrl.returncode}: {ctrl.stderr[-2000:]}")
    finally:
        _stop(plant)
        netem_out = _stop(netem) if netem is not None else ""
    rtt = read_tables(tmp / "plant.mcap", "/link/rtt")["/link/rtt"]
    t = rtt["stamp_ns"]
    start = t[0] + int(WARMUP_S * 1e9) if len(t) else 0
    out = {"rtt_s": rtt["rtt_s"][t >= start], "rtt_command_seq": rtt["command_seq"][t >= start],
           "loadavg": loadavg()}
    if netem is not None:
        table = read_tables(tmp / "netem.mcap", "/netem/delay")["/netem/delay"]
        fwd = ~table["dropped"] & (table["arrival_ns"] >= start)
        out["release_error_us"] = (table["release_ns"][fwd] - table["scheduled_ns"][fwd]) / 1e3
        down = fwd & (table["direction"] == "downlink")
        out["downlink"] = table["direction"][fwd] == "downlink"
        # what netem aimed at (rtt mode: the draw), and how often a command reached netem only
        # after its release time (then the plant measures more than the draw)
        out["drawn_s"] = table["drawn_s"][down]
        # the anchors in decision order, for the perfect sampler fed the same times
        order = np.argsort(table["arrival_ns"][down], kind="stable")
        out["anchor_s"] = (table["anchor_ns"][down][order] - start) / 1e9
        # per command: what the plant measured minus what netem drew (stalls, transit, tick)
        drawn = dict(zip(table["frame_seq"][down].tolist(), out["drawn_s"].tolist(),
                         strict=True))
        out["excess_s"] = np.array([r - drawn[c] for r, c in zip(
            out["rtt_s"].tolist(), out["rtt_command_seq"].tolist(), strict=True) if c in drawn])
        lead_ns = 250_000
        out["late_at_shim"] = float(np.mean(table["arrival_ns"][down] > table["anchor_ns"][down]
                                            + table["drawn_s"][down] * 1e9 - lead_ns))
        out["final"] = json.loads(netem_out.strip().splitlines()[-1])["final"]
    return out


def host_wakeup_latency_us(seconds: float = 3.0) -> dict[str, float]:
    """The host's floor for per-message release errors: a SCHED_FIFO thread (when permitted)
    that sleeps to absolute deadlines every 0.25 ms (netem's 4,000 frames/s) and notes, for
    every deadline, how late it got there. A stall of the host makes every deadline inside it
    late, as it does for netem's frames, so its p99 compares with netem's."""
    code = (
        "import os, time, json\n"
        "try:\n os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))\n"
        "except OSError:\n pass\n"
        f"t = time.monotonic_ns(); end = t + {int(seconds * 1e9)}; lat = []\n"
        "while t < end:\n"
        " t += 250000\n"
        " r = t - time.monotonic_ns()\n"
        " if r > 0: time.sleep(r / 1e9)\n"
        " lat.append((time.monotonic_ns() - t) / 1e3)\n"
        "print(json.dumps(lat))\n")
    lat = np.array(json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True,
                                             text=True, check=True).stdout))
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max())}


TICK_S = 0.0005  # the plant's tick: it measures each RTT at the tick that sees the command


def ideal_ks(model, n: int, anchors_s: np.ndarray, *, ordered: bool,
             seeds: int = 20) -> tuple[float, float]:
    """Median KS distance of `n` perfect draws: independent, or the exact in-order (fifo)
    path fed the run's own anchor times (what netem would give with perfect timing); and of
    the same draws as the plant would measure them with perfect timing, released half a tick
    early (netem's lead) and noticed at the plant's next tick."""
    from hil.channel import make_process

    times = np.maximum.accumulate(anchors_s[:n])  # a late anchor leaves with the latest
    raw, ticked = [], []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        if ordered:
            path = make_process(model, "fifo", seed=rng).sample_path(times)
        else:
            path = model.sample(rng, n)
        raw.append(stats.kstest(path, model.cdf).statistic)
        on_tick = np.ceil((path - TICK_S / 2) / TICK_S) * TICK_S
        ticked.append(stats.kstest(on_tick, model.cdf).statistic)
    return float(np.median(raw)), float(np.median(ticked))


def model_figures(model, run: dict, *, ordered: bool) -> dict:
    rtt = run["rtt_s"]
    ks = stats.kstest(rtt, model.cdf)
    perfect, perfect_on_tick = ideal_ks(model, rtt.size, run["anchor_s"], ordered=ordered)
    err = run["release_error_us"]
    down = err[run["downlink"]]
    return {
        "round_trips": int(rtt.size), "loadavg": run["loadavg"], "ks": float(ks.statistic),
        "ks_pvalue": float(ks.pvalue),
        "ks_first_10000": float(stats.kstest(rtt[:10_000], model.cdf).statistic),
        "ks_perfect_sampler_median": perfect,
        "ks_perfect_sampler_on_tick_median": perfect_on_tick,
        "rtt_mean_ms": float(rtt.mean() * 1e3), "model_mean_ms": model.mean() * 1e3,
        "rtt_p99_ms": float(np.percentile(rtt, 99) * 1e3),
        "model_p99_ms": float(model.ppf(0.99)) * 1e3,
        "release_error_us": {"p50": float(np.percentile(err, 50)),
                             "p99": float(np.percentile(err, 99)),
                             "downlink_p99": float(np.percentile(down, 99)),
                             "max": float(err.max())},
        "netem_dropped": run["final"]["dropped"],
        "ks_of_netem_draws": float(stats.kstest(run["drawn_s"], model.cdf).statistic),
        "commands_late_at_shim": run["late_at_shim"],
        "measured_minus_drawn_ms": {
            f"p{q}": float(np.percentile(run["excess_s"], q) * 1e3) for q in (10, 50, 90, 99)},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0,
                    help="controller run of the zero-delay and direct sessions")
    ap.add_argument("--every-sample-seconds", type=float, default=12.0,
                    help="controller run with the controller answering every sample: 10,000 "
                         "round trips when the loaded host lets it answer ~1,000/s")
    ap.add_argument("--periodic-seconds", type=float, default=105.0,
                    help="controller run in periodic mode (100 round trips/s)")
    ap.add_argument("--quick", action="store_true",
                    help="a short smoke run (4 s every-sample, 15 s periodic, 2 s the rest): "
                         "far fewer round trips, noisier figures")
    ap.add_argument("--transport", nargs="+", default=["tcp", "zenoh"])
    args = ap.parse_args()
    if args.quick:
        args.every_sample_seconds, args.periodic_seconds, args.seconds = 4.0, 15.0, 2.0
    model = parse_delay(DEFAULT_DELAY_SPEC)
    floor = host_wakeup_latency_us()
    print(f"host: a SCHED_FIFO thread sleeping to deadlines every 0.25 ms reaches them late by "
          f"p50 {floor['p50']:.0f} us, p99 {floor['p99']:.0f} us, max {floor['max']:.0f} us "
          f"(the floor of the release error here); load average {loadavg()}", flush=True)
    results: dict = {"host_wakeup_latency_us": floor, "quick": args.quick}
    with tempfile.TemporaryDirectory() as d:
        for transport in args.transport:
            ordered = transport == "tcp"
            r: dict = {}
            for mode, secs in (("every-sample", args.every_sample_seconds),
                               ("periodic", args.periodic_seconds)):
                tmp = Path(d) / f"{transport}-{mode}"
                tmp.mkdir()
                run = session(tmp, transport, DEFAULT_DELAY_SPEC, secs, mode)
                f = r[mode] = model_figures(model, run, ordered=ordered)
                short = "" if f["round_trips"] >= 10_000 else " (fewer than 10,000!)"
                print(f"{transport} {mode}: {f['round_trips']} round trips{short}, load "
                      f"{f['loadavg']}: KS {f['ks']:.4f} (first 10,000: "
                      f"{f['ks_first_10000']:.4f}; a perfect "
                      f"{'in-order ' if ordered else ''}sampler: median "
                      f"{f['ks_perfect_sampler_median']:.4f}, on the plant's tick "
                      f"{f['ks_perfect_sampler_on_tick_median']:.4f}); RTT mean "
                      f"{f['rtt_mean_ms']:.2f} "
                      f"ms (model {f['model_mean_ms']:.2f}), p99 {f['rtt_p99_ms']:.2f} ms "
                      f"(model {f['model_p99_ms']:.2f}); netem's own draws KS "
                      f"{f['ks_of_netem_draws']:.4f}, commands that reached netem after "
                      f"their release time {f['commands_late_at_shim']:.4f}; measured - drawn "
                      f"p50 {f['measured_minus_drawn_ms']['p50']:.2f} ms, p99 "
                      f"{f['measured_minus_drawn_ms']['p99']:.2f} ms; release error p50 "
                      f"{f['release_error_us']['p50']:.1f} us, p99 "
                      f"{f['release_error_us']['p99']:.1f} us", flush=True)
            runs = {}
            for name, delay in (("zero", "const:0"), ("direct", None)):
                tmp = Path(d) / f"{transport}-{name}"
                tmp.mkdir()
                runs[name] = session(tmp, transport, delay, args.seconds)
            zero, direct = runs["zero"]["rtt_s"], runs["direct"]["rtt_s"]
            r["zero_delay_rtt_ms"] = {"median": float(np.median(zero) * 1e3),
                                      "mean": float(zero.mean() * 1e3), "n": int(zero.size)}
            r["direct_rtt_ms"] = {"median": float(np.median(direct) * 1e3),
                                  "mean": float(direct.mean() * 1e3), "n": int(direct.size)}
            r["added_latency"] = {
                "median_ratio": r["zero_delay_rtt_ms"]["median"] / r["direct_rtt_ms"]["median"],
                "mean_ratio": r["zero_delay_rtt_ms"]["mean"] / r["direct_rtt_ms"]["mean"],
                "mean_difference_us": (r["zero_delay_rtt_ms"]["mean"]
                                       - r["direct_rtt_ms"]["mean"]) * 1e3}
            results[transport] = r
            print(f"{transport}: zero-delay RTT median/mean "
                  f"{r['zero_delay_rtt_ms']['median']:.3f}/{r['zero_delay_rtt_ms']['mean']:.3f}"
                  f" ms vs direct {r['direct_rtt_ms']['median']:.3f}/"
                  f"{r['direct_rtt_ms']['mean']:.3f} ms (mean ratio "
                  f"{r['added_latency']['mean_ratio']:.2f}, +"
                  f"{r['added_latency']['mean_difference_us']:.0f} us)", flush=True)
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
