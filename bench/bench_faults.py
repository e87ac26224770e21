"""Faults with real processes: how fast the plant goes safe, how far the piston moves, what
is lost (issue 8).

Each scenario runs plant_node, the controller (and netem where named) as processes over
loopback, with a moving reference (a 0.04 m sine, so that each fault finds the valve open),
injects one fault 3.5 s into the controller's run, and reads the plant's recording back with
`hil.analysis.watchdog_episodes`:

- ``controller-kill``: kill -9, a new controller 1.5 s later (tcp);
- ``controller-stop``: SIGSTOP for 1.5 s, then SIGCONT (tcp);
- ``netem-kill``: netem kill -9, restarted 1 s later (tcp);
- ``partition-tcp`` / ``partition-zenoh``: netem drops everything for 1 s;
- ``standby-takeover``: zenoh, a second controller standing by, the owner killed.

Per scenario, medians over `--rounds` (3): detection (fault to the first tick with the
watchdog bit), coasting (piston travel on the held command before that), excursion with the
valve closed, how long it stayed closed, the first valve command after (0: bumpless from the
closed valve), and plant ticks missing from the recording. Baseline in the same run: the
configured watchdog time (detection / watchdog), and ``no-fault``, the same session without a
fault (no episode, no gap). Run: ``python bench/bench_faults.py [--rounds 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.analysis import watchdog_episodes  # noqa: E402
from hil.link import free_tcp_port  # noqa: E402
from hil.recording.read import read_tables  # noqa: E402

WATCHDOG_S = 0.1
MOVING = ["--profile", "sine:amplitude=0.04,offset=0.1,frequency=0.25"]
DELAY = "gamma:shape=2,scale=0.004,loc=0.004"


def start(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def ep(transport: str) -> str:
    return f"{'tcp/' if transport == 'zenoh' else ''}127.0.0.1:{free_tcp_port()}"


def plant(listen: str, transport: str, record: Path, seconds: float) -> subprocess.Popen:
    return start("plant_node", "--transport", transport, "--listen", listen, "--duration",
                 str(seconds), "--record", str(record), "--rt-priority", "0")


def controller(connect: str, transport: str, seconds: float, *extra: str) -> subprocess.Popen:
    return start("controller_node", "--transport", transport, "--connect", connect,
                 "--duration", str(seconds), *MOVING, *extra)


def netem(listen: str, connect: str, transport: str, *extra: str) -> subprocess.Popen:
    return start("netem", "--transport", transport, "--listen", listen, "--connect", connect,
                 "--delay", DELAY, "--duration", "30", "--rt-priority", "0", *extra)


def kill(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return time.time_ns()


def scenario(name: str, record: Path) -> int:
    """Run one session with the named fault; returns the fault's wall time (ns)."""
    transport = "zenoh" if name in ("partition-zenoh", "standby-takeover") else "tcp"
    ep_p = ep(transport)
    procs: list[subprocess.Popen] = []
    try:
        procs.append(p := plant(ep_p, transport, record, 10))
        target = ep_p
        if name.startswith(("netem", "partition")):
            ep_n, ctl = ep(transport), f"127.0.0.1:{free_tcp_port()}"
            procs.append(n := netem(ep_n, ep_p, transport, "--control", ctl))
            target = ep_n
        time.sleep(1.5)
        prefix = ["--prefix", "hil/session/netem"] if target != ep_p and \
            transport == "zenoh" else []
        procs.append(c := controller(target, transport, 8, *prefix))
        if name == "standby-takeover":
            time.sleep(1.5)
            procs.append(controller(target, transport, 6))
            time.sleep(2.0)
        else:
            time.sleep(3.5)
        t_fault = time.time_ns()
        if name == "controller-kill":
            t_fault = kill(c)
            time.sleep(1.5)
            procs.append(controller(target, transport, 3))
        elif name == "controller-stop":
            c.send_signal(signal.SIGSTOP)
            time.sleep(1.5)
            c.send_signal(signal.SIGCONT)
        elif name == "netem-kill":
            t_fault = kill(n)
            time.sleep(1.0)
            procs.append(netem(target, ep_p, transport))
        elif name.startswith("partition"):
            host, port = ctl.rsplit(":", 1)
            with socket.create_connection((host, int(port)), timeout=10) as s:
                s.sendall(json.dumps({"partition_s": 1.0}).encode() + b"\n")
                s.makefile().readline()
        elif name == "standby-takeover":
            t_fault = kill(c)
        p.wait(timeout=60)
        return t_fault
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


def measure(name: str, tmp: Path, k: int) -> dict:
    record = tmp / f"{name}-{k}.mcap"
    t_fault = scenario(name, record)
    state = read_tables(record, "/plant/state")["/plant/state"]
    lost = int((np.diff(state["seq"]) != 1).sum())
    after = [e for e in watchdog_episodes(state) if e["trip_ns"] > t_fault - 200_000_000]
    if name == "no-fault":
        # ends of the session aside (the controller stops before the plant), no episode
        ctrl_end = [e for e in after if e["clear_ns"] is not None]
        return {"episodes": len(ctrl_end), "lost": lost}
    if not after:
        return {"episodes": 0, "lost": lost}
    e = after[0]
    return {"episodes": len(after), "lost": lost,
            "detection_s": (e["trip_ns"] - t_fault) / 1e9, "coast_m": e["coast_m"],
            "excursion_m": e["excursion_m"], "closed_s": e["closed_s"],
            "valve_max": e["valve_max"], "u_before": e["u_before"],
            "first_u": e["first_u"]}


SCENARIOS = ["no-fault", "controller-kill", "controller-stop", "netem-kill", "partition-tcp",
             "partition-zenoh", "standby-takeover"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = ap.parse_args()
    names = args.scenarios.split(",")
    print(f"load average at start {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results: dict[str, list[dict]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for name in names:
                r = measure(name, Path(tmp), k)
                results[name].append(r)
                print(f"round {k + 1} {name:<17} {json.dumps(r)}", flush=True)
    print(f"load average at end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"\nmedians over {args.rounds} rounds; baseline: watchdog {WATCHDOG_S * 1e3:.0f} ms, "
          f"and the same session without a fault")
    print(f"{'scenario':<17} {'detect ms':>9} {'/watchdog':>9} {'coast mm':>8} "
          f"{'closed mm':>9} {'closed s':>8} {'valve max':>9} {'first u':>8} {'|u| before':>10} "
          f"{'lost':>4}")
    for name, rs in results.items():
        def med(key: str, rs: list[dict] = rs) -> float:
            vals = [r[key] for r in rs if r.get(key) is not None]
            return float(np.median(vals)) if vals else float("nan")
        lost = max(r["lost"] for r in rs)
        if name == "no-fault":
            print(f"{name:<17} {'-':>9} {'-':>9} {'-':>8} {'-':>9} {'-':>8} {'-':>9} {'-':>8} "
                  f"{'-':>10} {lost:>4}   (episodes: {[r['episodes'] for r in rs]})")
            continue
        print(f"{name:<17} {med('detection_s') * 1e3:9.0f} "
              f"{med('detection_s') / WATCHDOG_S:9.2f} {med('coast_m') * 1e3:8.2f} "
              f"{med('excursion_m') * 1e3:9.3f} {med('closed_s'):8.2f} "
              f"{med('valve_max'):9.4f} {med('first_u'):+8.4f} {med('u_before'):10.3f} "
              f"{lost:>4}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
