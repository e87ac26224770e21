"""The netem shim between the real plant_node and controller_node processes, over TCP and zenoh.

For each transport, in one run of this script:

1. default model (`DEFAULT_DELAY_SPEC`) through the shim, controller in every-sample mode
   (2,000 round trips/s): the KS distance of the RTTs the plant measured (its /link/rtt
   topic) from the model's CDF, and the shim's release error (actual - scheduled release,
   from its /netem/delay topic);
2. `const:0` through the shim and 3. a direct plant <-> controller connection: the shim's own
   added latency (RTT medians and means, ratio and difference).

    .venv/bin/python bench/bench_netem.py [--seconds 6] [--transport tcp zenoh]

About 10 s per session, six sessions. Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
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

WARMUP_S = 0.5  # RTTs of the first half second (process start-up) are left out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
        raise RuntimeError(f"{proc.args[2]} exited {proc.returncode}: {err[-2000:]}")
    return out


def session(tmp: Path, transport: str, delay: str | None, seconds: float) -> dict:
    """One session; `delay` None means a direct connection (no shim)."""
    py = [sys.executable, "-m"]
    p_plant, p_netem = free_port(), free_port()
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
                      f"{tag}/controller"],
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
    keep = t >= t[0] + int(WARMUP_S * 1e9) if len(t) else np.zeros(0, bool)
    out = {"rtt_s": rtt["rtt_s"][keep]}
    if netem is not None:
        table = read_tables(tmp / "netem.mcap", "/netem/delay")["/netem/delay"]
        fwd = ~table["dropped"]
        out["release_error_us"] = (table["release_ns"][fwd] - table["scheduled_ns"][fwd]) / 1e3
        out["downlink"] = table["direction"][fwd] == "downlink"
        out["final"] = json.loads(netem_out.strip().splitlines()[-1])["final"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=6.0, help="controller run per session")
    ap.add_argument("--transport", nargs="+", default=["tcp", "zenoh"])
    args = ap.parse_args()
    model = parse_delay(DEFAULT_DELAY_SPEC)
    results = {}
    with tempfile.TemporaryDirectory() as d:
        for transport in args.transport:
            runs = {}
            for name, delay in (("model", DEFAULT_DELAY_SPEC), ("zero", "const:0"),
                                ("direct", None)):
                tmp = Path(d) / f"{transport}-{name}"
                tmp.mkdir()
                runs[name] = session(tmp, transport, delay, args.seconds)
            rtt = runs["model"]["rtt_s"]
            ks = stats.kstest(rtt, model.cdf)
            err = runs["model"]["release_error_us"]
            down = err[runs["model"]["downlink"]]
            zero, direct = runs["zero"]["rtt_s"], runs["direct"]["rtt_s"]
            r = {
                "round_trips": int(rtt.size), "ks": float(ks.statistic),
                "ks_pvalue": float(ks.pvalue),
                "rtt_mean_ms": float(rtt.mean() * 1e3), "model_mean_ms": model.mean() * 1e3,
                "rtt_p99_ms": float(np.percentile(rtt, 99) * 1e3),
                "model_p99_ms": float(model.ppf(0.99)) * 1e3,
                "release_error_us": {"p50": float(np.percentile(err, 50)),
                                     "p99": float(np.percentile(err, 99)),
                                     "downlink_p99": float(np.percentile(down, 99)),
                                     "max": float(err.max())},
                "netem_dropped": runs["model"]["final"]["dropped"],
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
                  f"(p {r['ks_pvalue']:.2g}); RTT mean {r['rtt_mean_ms']:.2f} ms "
                  f"(model {r['model_mean_ms']:.2f}), p99 {r['rtt_p99_ms']:.2f} ms "
                  f"(model {r['model_p99_ms']:.2f}); release error p50 "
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
