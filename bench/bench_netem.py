"""The netem shim between the real plant_node and controller_node processes, over TCP and zenoh.

For each transport, in one run of this script:

1. default model (`DEFAULT_DELAY_SPEC`) through the shim, controller in every-sample mode
   (2,000 round trips/s): the KS distance of the RTTs the plant measured (its /link/rtt
   topic) from the model's CDF, and the shim's release error (actual - scheduled release,
   from its /netem/delay topic);
   these sessions run longer (--model-seconds): an in-order path at 2 kHz decorrelates
   only over ~40 round trips, so the same KS noise needs more of them (docs/netem.md), and a
   loaded host slows the controller's answers. The first 10,000 are reported too, and next
   to each KS the median a perfect sampler shows at that count (independent draws for zenoh,
   the exact in-order path for tcp);
2. `const:0` through the shim and 3. a direct plant <-> controller connection: the shim's own
   added latency (RTT medians and means, ratio and difference).

    .venv/bin/python bench/bench_netem.py [--model-seconds 25] [--seconds 5] [--transport tcp zenoh]

About 10 s per session (30 s for the model sessions), six sessions, plus 2 s measuring
how late a sleeping real-time thread wakes on this host (the floor of any release error).
Prints one line per transport and one JSON line.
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

from hil.delay import DEFAULT_DELAY_SPEC, parse_delay
from hil.recording.read import read_tables
from hil.transport import free_tcp_port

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


def session(tmp: Path, transport: str, delay: str | None, seconds: float,
            netem_args: tuple[str, ...] = ()) -> dict:
    """One session; `delay` None means a direct connection (no shim)."""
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
                  _ep(transport, target), "--duration", str(seconds), "--mode", "every-sample",
                  *ctrl_prefix], capture_output=True, text=True, timeout=seconds + 60)
        if ctrl.returncode != 0:
            raise RuntimeError(f"controller exited {ctrl.returncode}: {ctrl.stderr[-2000:]}")
    finally:
        _stop(plant)
        netem_out = _stop(netem) if netem is not None else ""
    rtt = read_tables(tmp / "plant.mcap", "/link/rtt")["/link/rtt"]
    t = rtt["stamp_ns"]
    start = t[0] + int(WARMUP_S * 1e9) if len(t) else 0
    out = {"rtt_s": rtt["rtt_s"][t >= start], "rtt_command_seq": rtt["command_seq"][t >= start]}
    if netem is not None:
        table = read_tables(tmp / "netem.mcap", "/netem/delay")["/netem/delay"]
        fwd = ~table["dropped"] & (table["arrival_ns"] >= start)
        out["release_error_us"] = (table["release_ns"][fwd] - table["scheduled_ns"][fwd]) / 1e3
        down = fwd & (table["direction"] == "downlink")
        out["downlink"] = table["direction"][fwd] == "downlink"
        # what netem aimed at (rtt mode: the draw), and how often a command reached netem only
        # after its release time (then the plant measures more than the draw)
        out["drawn_s"] = table["drawn_s"][down]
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


def ideal_ks(model, n: int, *, ordered: bool, seeds: int = 20) -> float:
    """Median KS distance of `n` perfect draws: independent, or the exact in-order (fifo)
    path at the 2 kHz publish interval."""
    from hil.delay import make_process

    out = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        if ordered:
            path = make_process(model, "fifo", seed=rng, interval_s=0.0005).sample_path(
                np.arange(n) * 0.0005)
        else:
            path = model.sample(rng, n)
        out.append(stats.kstest(path, model.cdf).statistic)
    return float(np.median(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0,
                    help="controller run of the zero-delay and direct sessions")
    ap.add_argument("--model-seconds", type=float, default=25.0,
                    help="controller run of the model sessions: at least 10,000 round trips "
                         "when the loaded host lets the controller answer only ~500/s, and an "
                         "in-order path needs more for the same KS noise (docs/netem.md)")
    ap.add_argument("--transport", nargs="+", default=["tcp", "zenoh"])
    args = ap.parse_args()
    model = parse_delay(DEFAULT_DELAY_SPEC)
    floor = host_wakeup_latency_us()
    print(f"host: a SCHED_FIFO thread sleeping to deadlines every 0.25 ms reaches them late by "
          f"p50 {floor['p50']:.0f} us, p99 {floor['p99']:.0f} us, max {floor['max']:.0f} us "
          f"(the floor of the release error here)", flush=True)
    results: dict = {"host_wakeup_latency_us": floor}
    with tempfile.TemporaryDirectory() as d:
        for transport in args.transport:
            runs = {}
            for name, delay in (("model", DEFAULT_DELAY_SPEC), ("zero", "const:0"),
                                ("direct", None)):
                tmp = Path(d) / f"{transport}-{name}"
                tmp.mkdir()
                secs = args.model_seconds if name == "model" else args.seconds
                runs[name] = session(tmp, transport, delay, secs)
            rtt = runs["model"]["rtt_s"]
            ks = stats.kstest(rtt, model.cdf)
            ideal = ideal_ks(model, rtt.size, ordered=transport == "tcp")
            first = stats.kstest(rtt[:10_000], model.cdf).statistic
            err = runs["model"]["release_error_us"]
            down = err[runs["model"]["downlink"]]
            zero, direct = runs["zero"]["rtt_s"], runs["direct"]["rtt_s"]
            r = {
                "round_trips": int(rtt.size), "ks": float(ks.statistic),
                "ks_pvalue": float(ks.pvalue), "ks_first_10000": float(first),
                "ks_perfect_sampler_median": ideal,
                "rtt_mean_ms": float(rtt.mean() * 1e3), "model_mean_ms": model.mean() * 1e3,
                "rtt_p99_ms": float(np.percentile(rtt, 99) * 1e3),
                "model_p99_ms": float(model.ppf(0.99)) * 1e3,
                "release_error_us": {"p50": float(np.percentile(err, 50)),
                                     "p99": float(np.percentile(err, 99)),
                                     "downlink_p99": float(np.percentile(down, 99)),
                                     "max": float(err.max())},
                "netem_dropped": runs["model"]["final"]["dropped"],
                "ks_of_netem_draws": float(stats.kstest(runs["model"]["drawn_s"],
                                                        model.cdf).statistic),
                "commands_late_at_shim": runs["model"]["late_at_shim"],
                "measured_minus_drawn_ms": {
                    f"p{q}": float(np.percentile(runs["model"]["excess_s"], q) * 1e3)
                    for q in (10, 50, 90, 99)},
                "zero_delay_rtt_ms": {"median": float(np.median(zero) * 1e3),
                                      "mean": float(zero.mean() * 1e3), "n": int(zero.size)},
                "direct_rtt_ms": {"median": float(np.median(direct) * 1e3),
                                  "mean": float(direct.mean() * 1e3), "n": int(direct.size)},
            }
            r["added_latency"] = {
                "median_ratio": r["zero_delay_rtt_ms"]["median"] / r["direct_rtt_ms"]["median"],
                "mean_ratio": r["zero_delay_rtt_ms"]["mean"] / r["direct_rtt_ms"]["mean"],
                "mean_difference_us": (r["zero_delay_rtt_ms"]["mean"]
                                       - r["direct_rtt_ms"]["mean"]) * 1e3}
            results[transport] = r
            print(f"{transport}: {r['round_trips']} round trips, KS {r['ks']:.4f} "
                  f"(first 10,000: {first:.4f}; a perfect "
                  f"{'in-order ' if transport == 'tcp' else ''}"
                  f"sampler: median {ideal:.4f}); RTT mean {r['rtt_mean_ms']:.2f} ms "
                  f"(model {r['model_mean_ms']:.2f}), p99 {r['rtt_p99_ms']:.2f} ms "
                  f"(model {r['model_p99_ms']:.2f}); netem's own draws KS "
                  f"{r['ks_of_netem_draws']:.4f}, commands that reached netem after their "
                  f"release time {r['commands_late_at_shim']:.4f}; measured - drawn p50 "
                  f"{r['measured_minus_drawn_ms']['p50']:.2f} ms, p99 "
                  f"{r['measured_minus_drawn_ms']['p99']:.2f} ms; release error p50 "
                  f"{r['release_error_us']['p50']:.1f} us, p99 "
                  f"{r['release_error_us']['p99']:.1f} us; zero-delay RTT median/mean "
                  f"{r['zero_delay_rtt_ms']['median']:.3f}/{r['zero_delay_rtt_ms']['mean']:.3f}"
                  f" ms vs direct {r['direct_rtt_ms']['median']:.3f}/"
                  f"{r['direct_rtt_ms']['mean']:.3f} ms (mean ratio "
                  f"{r['added_latency']['mean_ratio']:.2f}, +"
                  f"{r['added_latency']['mean_difference_us']:.0f} us)", flush=True)
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
