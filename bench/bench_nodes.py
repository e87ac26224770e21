"""Plant tick timing with plant, controller and recording all running (issue 5).

Starts plant_node and controller_node as two processes over one transport, both recording,
for `--duration` s (default 60), and reads the plant's /plant/timing back: tick lateness
p50/p99/p99.9 and overruns. Baseline in the same run: the same Ticker loop with no work, no
link and no recorder (what Python's sleep on this host gives at all). Targets: lateness p99
<= 100 µs, overruns <= 0.1 % of ticks. Run: `python bench/bench_nodes.py --transport tcp`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.clock import SystemClock  # noqa: E402
from hil.recording.read import read_tables  # noqa: E402
from hil.rt import Ticker, configure_realtime  # noqa: E402
from hil.transport import free_tcp_port  # noqa: E402


def bare_ticker(seconds: float, spin_us: float) -> np.ndarray:
    """Lateness (µs) of an empty 2 kHz Ticker loop in this process."""
    configure_realtime(priority=50)
    ticker = Ticker(500_000, SystemClock(), spin_ns=int(spin_us * 1e3))
    out = [ticker.wait().lateness_ns for _ in range(int(seconds * 2000))]
    return np.asarray(out, dtype=float) / 1e3


def nodes(transport: str, seconds: float, tmp: Path, spin_us: float) -> dict:
    port = free_tcp_port()
    ep = f"127.0.0.1:{port}" if transport == "tcp" else f"tcp/127.0.0.1:{port}"
    plant = subprocess.Popen([sys.executable, "-m", "plant_node", "--transport", transport,
                              "--listen", ep, "--duration", str(seconds + 2), "--record",
                              str(tmp / "plant.mcap"), "--spin-us", str(spin_us)],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    time.sleep(1.0)
    ctrl = subprocess.Popen([sys.executable, "-m", "controller_node", "--transport", transport,
                             "--connect", ep, "--duration", str(seconds), "--record",
                             str(tmp / "controller.mcap")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out, _ = plant.communicate(timeout=seconds + 60)
    ctrl.wait(timeout=30)
    final = json.loads(out.strip().splitlines()[-1])["final"]
    timing = read_tables(tmp / "plant.mcap", "/plant/timing")["/plant/timing"]
    lat = timing["lateness_ns"].astype(float) / 1e3
    return {"lateness_us": lat, "overruns": int(timing["overrun"].sum()), "ticks": len(lat),
            "realtime": final["realtime"], "rtt_median_s": final["rtt_mean_s"]}


def pct(a: np.ndarray) -> str:
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return f"p50 {p50:7.1f}  p99 {p99:7.1f}  p99.9 {p999:8.1f} µs"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--transport", choices=["tcp", "zenoh"], default="tcp")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--spin-us", type=float, default=100.0)
    args = ap.parse_args()
    base = bare_ticker(min(10.0, args.duration), args.spin_us)
    with tempfile.TemporaryDirectory() as tmp:
        r = nodes(args.transport, args.duration, Path(tmp), args.spin_us)
    lat = r["lateness_us"]
    print(f"baseline, empty Ticker loop ({len(base)} ticks): {pct(base)}")
    print(f"plant + controller + recording over {args.transport} ({r['ticks']} ticks): "
          f"{pct(lat)}")
    print(f"overruns {r['overruns']} = {r['overruns'] / r['ticks']:.3%} of ticks "
          f"(target <= 0.1 %); p99 ratio to baseline "
          f"{np.percentile(lat, 99) / max(np.percentile(base, 99), 1e-3):.2f}x")
    print(f"scheduling: {r['realtime']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
