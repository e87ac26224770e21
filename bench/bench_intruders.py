"""Do intruders on the plant's port disturb the 2 kHz loop or steal control? (issue 8)

Each scenario runs one plant_node and one legit controller_node for `--duration` s (default
20) of measurement, and beside them, from a helper process, an intruder:

- ``baseline`` / ``zenoh-baseline``: no intruder (tcp / zenoh);
- ``idle``: `--clients` (8) TCP clients connect to the plant's port and send nothing (never
  read either); closed by the plant, each reconnects after `--reconnect-ms` (10 ms);
- ``garbage``: the same clients send random bytes (4 KiB every 1 ms each) interleaved with
  well-framed COMMANDs with random fields (wrong session, random controller id, half of them
  with a random HMAC tag), reading and discarding whatever comes back;
- ``squat-idle`` / ``squat-garbage``: the same intruders, but connected *before* the legit
  controller: they hold the one client slot of the TCP link first (what a port scanner or a
  stuck client would do after a plant restart);
- ``zenoh-rogue``: the plant and controller over zenoh, and a rogue zenoh session (peer mode,
  scouting off, connected to the plant's endpoint) publishing random bytes and wrong-session
  COMMANDs on ``hil/session/command`` at 1 kHz each.

The intruders start once the legit controller drives the plant (its status shows commands);
the squatters 0.5 s before the controller starts. Measured window: from 0.5 s after that point
for `--duration` s, from the plant's recording: tick lateness p50/p99/p99.9 (/plant/timing),
overruns, the fraction of samples with the watchdog bit set (/plant/state: 0 means the legit
controller kept control all along), and the counters of the plant's final JSON and the
controller's statistics. Scenarios interleave round-robin over `--rounds` (3) rounds, each
round starting one scenario later, so host noise hits them alike; the table shows medians over
rounds, p99 ratios to the baseline of the same transport and round, and the baseline's own
round-to-round spread. Target: lateness p99 unchanged within noise, control kept.

Run: ``python bench/bench_intruders.py --duration 20 --rounds 3`` (about 10 minutes with all
seven scenarios; ``--scenarios baseline,idle,garbage`` for fewer).
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import random
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil import wire  # noqa: E402
from hil.link import free_tcp_port, parse_host_port  # noqa: E402
from hil.recording.read import read_tables  # noqa: E402

SCENARIOS = {  # name: (transport, intruder mode or None, intruders before the controller)
    "baseline": ("tcp", None, False),
    "idle": ("tcp", "idle", False),
    "garbage": ("tcp", "garbage", False),
    "squat-idle": ("tcp", "idle", True),
    "squat-garbage": ("tcp", "garbage", True),
    "zenoh-baseline": ("zenoh", None, False),
    "zenoh-rogue": ("zenoh", "zenoh", False),
}
BASELINE = {"tcp": "baseline", "zenoh": "zenoh-baseline"}
COMMAND_KEY = "hil/session/command"
CHUNK = 4096  # garbage bytes per client per period
PERIOD_S = 1e-3  # intruder send period


# --- the intruder (runs in its own process: `--intruder MODE`) ------------------------------

def random_commands(rng: random.Random, n: int) -> list[bytes]:
    """Well-framed COMMANDs with random fields; every other one signed with a random key."""
    out = []
    for i in range(n):
        echo = rng.randrange(1, 1 << 32)
        cmd = wire.Command(seq=rng.randrange(1, 1 << 32), stamp_ns=rng.randrange(1, 1 << 62),
                           u=rng.uniform(-1.0, 1.0), echo_seq=echo,
                           echo_stamp_ns=rng.randrange(1, 1 << 62),
                           session=rng.randrange(1, 1 << 32),
                           controller_id=rng.randrange(1, 1 << 32))
        out.append(cmd.encode(rng.randbytes(32) if i % 2 else None))
    return out


class _Client:
    __slots__ = ("sock", "pending", "next_connect", "since")

    def __init__(self) -> None:
        self.sock: socket.socket | None = None
        self.pending = False  # a non-blocking connect under way
        self.next_connect = 0.0
        self.since = 0.0


def tcp_intruder(target: str, mode: str, clients: int, seconds: float, reconnect_s: float,
                 stop: threading.Event, rng: random.Random) -> dict[str, Any]:
    """`clients` TCP connections to `target` for at most `seconds`: idle or sending garbage.

    Idle clients never read (they poll only for the peer's close); garbage clients read and
    discard. A closed connection is reopened after `reconnect_s`. Connects are non-blocking,
    so a client waiting for the plant's full accept queue does not hold up the others."""
    host, port = parse_host_port(target)
    pool = os.urandom(1 << 20)
    frames = random_commands(rng, 256)
    stats: Counter[str] = Counter()
    max_hold = 0.0
    poller = select.poll()
    by_fd: dict[int, _Client] = {}
    cs = [_Client() for _ in range(clients)]
    events = select.POLLRDHUP | (select.POLLIN if mode == "garbage" else 0)

    def close(c: _Client, why: str) -> None:
        nonlocal max_hold
        sock, c.sock = c.sock, None
        by_fd.pop(sock.fileno(), None)
        poller.unregister(sock)
        sock.close()
        stats[why] += 1
        if not c.pending:
            max_hold = max(max_hold, time.monotonic() - c.since)
        c.pending = False
        c.next_connect = time.monotonic() + reconnect_s

    def connect(c: _Client) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        err = sock.connect_ex((host, port))
        if err not in (0, errno.EINPROGRESS):
            sock.close()
            stats["connect_failed"] += 1
            c.next_connect = time.monotonic() + reconnect_s
            return
        c.sock, c.pending, c.since = sock, True, time.monotonic()
        by_fd[sock.fileno()] = c
        poller.register(sock, select.POLLOUT)

    def connected(c: _Client) -> None:
        c.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c.pending, c.since = False, time.monotonic()
        poller.modify(c.sock, events)
        if not stats["connects"]:
            print(json.dumps({"ready": True}), flush=True)
        stats["connects"] += 1

    end = time.monotonic() + seconds
    next_send = time.monotonic()
    i = 0
    while not stop.is_set() and (now := time.monotonic()) < end:
        for c in cs:
            if c.sock is None and now >= c.next_connect:
                connect(c)
            elif c.pending and now - c.since > 1.0:  # SYN dropped by a full accept queue
                close(c, "connect_timeout")
        wait_ms = max(0.0, (next_send - time.monotonic()) * 1e3) if mode == "garbage" else 5.0
        for fd, ev in poller.poll(wait_ms):
            c = by_fd.get(fd)
            if c is None or c.sock is None:
                continue
            if c.pending:
                bad = ev & (select.POLLERR | select.POLLHUP)
                if not bad and c.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) == 0:
                    connected(c)
                else:
                    close(c, "connect_failed")
                continue
            if ev & select.POLLIN:
                try:
                    data = c.sock.recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    data = b""
                if data:
                    stats["bytes_received"] += len(data)
                    continue
            close(c, "closed_by_peer")
        if mode != "garbage" or time.monotonic() < next_send:
            continue
        next_send = max(next_send + PERIOD_S, time.monotonic() - 0.05)  # no burst after a stall
        for c in cs:
            if c.sock is None or c.pending:
                continue
            off = rng.randrange(len(pool) - CHUNK)
            payload = pool[off:off + CHUNK] + frames[i % len(frames)]
            i += 1
            try:
                n = c.sock.send(payload)
            except BlockingIOError:
                stats["send_blocked"] += 1
                continue
            except OSError:
                close(c, "send_failed")
                continue
            stats["bytes_sent"] += n
            stats["frames_sent"] += n == len(payload)
    now = time.monotonic()
    for c in cs:
        if c.sock is not None:
            if not c.pending:
                max_hold = max(max_hold, now - c.since)
            c.sock.close()
    return dict(stats) | {"max_hold_s": round(max_hold, 3)}


def zenoh_intruder(target: str, seconds: float, stop: threading.Event,
                   rng: random.Random) -> dict[str, Any]:
    """A rogue zenoh session on the plant's endpoint: garbage and wrong-session COMMANDs on
    the command key, one of each every millisecond, for at most `seconds`."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([target]))
    session = zenoh.open(conf)
    stats: Counter[str] = Counter()
    try:
        pub = session.declare_publisher(COMMAND_KEY)
        print(json.dumps({"ready": True}), flush=True)
        pool = os.urandom(1 << 20)
        frames = random_commands(rng, 256)
        end = time.monotonic() + seconds
        next_send = time.monotonic()
        while not stop.is_set() and time.monotonic() < end:
            pause = next_send - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            next_send = max(next_send + PERIOD_S, time.monotonic() - 0.05)
            n = rng.randrange(1, 600)
            off = rng.randrange(len(pool) - n)
            pub.put(pool[off:off + n])
            pub.put(frames[stats["frames_sent"] % len(frames)])
            stats["garbage_sent"] += 1
            stats["frames_sent"] += 1
        pub.undeclare()
    finally:
        session.close()
    return dict(stats)


def intruder_main(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rng = random.Random(args.seed)
    t0, cpu0 = time.monotonic(), sum(os.times()[:2])  # after the imports
    if args.intruder == "zenoh":
        stats = zenoh_intruder(args.target, args.seconds, stop, rng)
    else:
        stats = tcp_intruder(args.target, args.intruder, args.clients, args.seconds,
                             args.reconnect_ms / 1e3, stop, rng)
    stats["seconds"] = round(time.monotonic() - t0, 3)
    stats["cpu_s"] = round(sum(os.times()[:2]) - cpu0, 3)
    print(json.dumps(stats), flush=True)
    return 0


# --- one scenario run ---------------------------------------------------------------------

class _LineReader(threading.Thread):
    """Drains a child's stdout, keeping its last JSON line."""

    def __init__(self, stream: Any) -> None:
        super().__init__(daemon=True)
        self.stream, self.last = stream, None
        self.start()

    def run(self) -> None:
        for line in self.stream:
            try:
                self.last = json.loads(line)
            except ValueError:
                continue


def _wait_for(predicate: Any, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _stop(proc: subprocess.Popen | None, timeout_s: float) -> None:
    """SIGINT (a node's clean stop), then kill if it does not end in time."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def run_scenario(name: str, args: argparse.Namespace, tmp: Path, seed: int) -> dict[str, Any]:
    transport, mode, before = SCENARIOS[name]
    port = free_tcp_port()
    ep = f"127.0.0.1:{port}" if transport == "tcp" else f"tcp/127.0.0.1:{port}"
    rec, err_path, cstats = tmp / f"{name}.mcap", tmp / f"{name}.err", tmp / f"{name}.ctrl.json"
    for p in (rec, cstats):
        p.unlink(missing_ok=True)
    bound = args.duration + 60  # every child also ends by itself
    plant = ctrl = intruder = None
    try:
        with open(err_path, "w") as err:
            plant = subprocess.Popen(
                [sys.executable, "-m", "plant_node", "--transport", transport, "--listen", ep,
                 "--duration", str(bound), "--record", str(rec),
                 "--rt-priority", str(args.rt_priority)],
                stdout=subprocess.PIPE, stderr=err, text=True)
        if not _wait_for(lambda: "session id" in err_path.read_text(), 30):
            raise RuntimeError(f"{name}: the plant did not start:\n{err_path.read_text()}")

        def start_intruder() -> _LineReader:
            nonlocal intruder
            intruder = subprocess.Popen(
                [sys.executable, __file__, "--intruder", mode, "--target", ep,
                 "--clients", str(args.clients), "--reconnect-ms", str(args.reconnect_ms),
                 "--seconds", str(bound), "--seed", str(seed)],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            lines = _LineReader(intruder.stdout)
            if not _wait_for(lambda: lines.last is not None, 20):
                raise RuntimeError(f"{name}: the intruder did not get going")
            return lines

        intruder_out = None
        if mode and before:
            intruder_out = start_intruder()  # it holds the slot before the controller comes
            time.sleep(0.5)
        ctrl = subprocess.Popen(
            [sys.executable, "-m", "controller_node", "--transport", transport, "--connect", ep,
             "--duration", str(bound), "--status", "--stats-json", str(cstats)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        ctrl_status = _LineReader(ctrl.stdout)
        in_control = _wait_for(lambda: (ctrl_status.last or {}).get("commands", 0) > 0,
                               3.0 if before else 20.0)
        if mode and not before:
            intruder_out = start_intruder()
        t_go = time.time_ns()
        time.sleep(0.5)
        cpu0 = _cpu_s(plant.pid)
        time.sleep(args.duration)
        plant_cpu = (_cpu_s(plant.pid) - cpu0) / args.duration
        time.sleep(0.5)
        istats: dict[str, Any] = {}
        if intruder is not None and intruder_out is not None:
            _stop(intruder, 10)
            intruder_out.join(timeout=5)
            istats = {k: v for k, v in (intruder_out.last or {}).items() if k != "ready"}
        _stop(ctrl, 15)
        _stop(plant, 30)
        lines = plant.stdout.read().strip().splitlines() if plant.stdout else []
        if not lines:
            raise RuntimeError(f"{name}: no final JSON from the plant:\n{err_path.read_text()}")
        final = json.loads(lines[-1])["final"]
    finally:
        for p in (intruder, ctrl, plant):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(timeout=5)
    tables = read_tables(rec, ["/plant/timing", "/plant/state"])
    lo, hi = t_go + 500_000_000, t_go + 500_000_000 + int(args.duration * 1e9)
    timing, state = tables["/plant/timing"], tables["/plant/state"]
    tmask = (timing["stamp_ns"] >= lo) & (timing["stamp_ns"] < hi)
    smask = (state["stamp_ns"] >= lo) & (state["stamp_ns"] < hi)
    lat = timing["lateness_ns"][tmask].astype(float) / 1e3
    compute = timing["compute_ns"][tmask].astype(float) / 1e3
    overruns = int(timing["overrun"][tmask].sum())
    status = state["status"][smask].astype(np.int64)
    p50, p99, p999 = np.percentile(lat, [50, 99, 99.9])
    ctrl_final = json.loads(cstats.read_text())["final"] if cstats.exists() else {}
    rec_size = rec.stat().st_size
    rec.unlink()
    return {"scenario": name, "p50": p50, "p99": p99, "p999": p999, "ticks": len(lat),
            "compute_p50": float(np.percentile(compute, 50)),
            "compute_p99": float(np.percentile(compute, 99)), "plant_cpu": plant_cpu,
            "overruns": overruns,
            "watchdog": float(np.mean((status & wire.STATUS_WATCHDOG) != 0))
            if len(status) else float("nan"),
            "in_control_at_start": in_control,
            "plant_rejected": final["rejected"], "plant_commands": final["commands"],
            "watchdog_trips": final["watchdog_trips"], "owners": final["owners"],
            "link": final["link"], "ctrl_commands": ctrl_final.get("commands"),
            "intruder": istats, "realtime": final["realtime"], "recording_bytes": rec_size}


# --- report -------------------------------------------------------------------------------

def _med(rows: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in rows]))


def report(results: dict[str, list[dict]]) -> None:
    print("\nmedians over rounds; lateness in µs over the measured window; ratio = p99 / p99 of "
          "the same transport's baseline in the same round")
    cols = [("scenario", 15), ("p50", 7), ("p99", 8), ("p99.9", 9), ("ovr %", 7),
            ("p99 ratio", 18), ("cmp p99", 9), ("cpu", 6), ("wdog", 7), ("trips", 6),
            ("ctrl cmds", 10), ("rejected", 9), ("refused", 8), ("link rej", 9),
            ("conn/s", 7), ("i cpu", 6)]
    print("".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}" for i, (c, w) in enumerate(cols)))
    print("-" * sum(w for _, w in cols))
    for name, rows in results.items():
        base = results.get(BASELINE[SCENARIOS[name][0]])
        ratios = [r["p99"] / b["p99"] for r, b in zip(rows, base, strict=False)] if base else []
        ratio = (f"{np.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})"
                 if ratios else "-")
        ovr = float(np.median([r["overruns"] / max(r["ticks"], 1) for r in rows])) * 100
        secs = [max(r["intruder"].get("seconds", 1.0), 1e-3) for r in rows]
        conn = [r["intruder"].get("connects", 0) / t for r, t in zip(rows, secs, strict=True)]
        icpu = [r["intruder"].get("cpu_s", 0.0) / t for r, t in zip(rows, secs, strict=True)]
        cells = [f"{_med(rows, 'p50'):.1f}", f"{_med(rows, 'p99'):.1f}",
                 f"{_med(rows, 'p999'):.1f}", f"{ovr:.2f}", ratio,
                 f"{_med(rows, 'compute_p99'):.1f}", f"{_med(rows, 'plant_cpu'):.2f}",
                 f"{_med(rows, 'watchdog'):.3f}", f"{_med(rows, 'watchdog_trips'):.0f}",
                 f"{np.median([r['ctrl_commands'] or 0 for r in rows]):.0f}",
                 f"{np.median([sum(r['plant_rejected'].values()) for r in rows]):.0f}",
                 f"{np.median([r['link']['refused'] for r in rows]):.0f}",
                 f"{np.median([r['link']['rejected'] for r in rows]):.0f}",
                 f"{np.median(conn):.0f}", f"{np.median(icpu):.2f}"]
        print(f"{name:<15}" + "".join(f"{c:>{w}}" for c, (_, w) in zip(cells, cols[1:],
                                                                        strict=True)))
    print("\nper round p99 (µs):")
    for name, rows in results.items():
        print(f"  {name:<15}" + "  ".join(f"{r['p99']:7.1f}" for r in rows))
    for transport, bname in BASELINE.items():
        rows = results.get(bname)
        if rows and len(rows) > 1:
            p99 = [r["p99"] for r in rows]
            print(f"{transport} baseline p99 spread over rounds: {min(p99):.1f}-{max(p99):.1f} "
                  f"µs (max/min {max(p99) / min(p99):.2f})")
    print("\nplant reject reasons and intruder counters (last round):")
    for name, rows in results.items():
        r = rows[-1]
        if r["intruder"] or r["plant_rejected"]:
            print(f"  {name:<15}rejected {r['plant_rejected']}  link {r['link']}\n"
                  f"  {'':<15}intruder {r['intruder']}")
    print("\nwdog: fraction of plant samples in the window with the watchdog bit set (0: the "
          "legit controller kept control); trips: whole run (1 = the controller's stop at the "
          "end); cmp p99: tick compute time p99 (µs); cpu / i cpu: CPU cores used by the plant "
          "/ the intruder process; conn/s: intruder connections per second")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="measured seconds per run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS),
                    help=f"comma-separated subset of {','.join(SCENARIOS)}")
    ap.add_argument("--clients", type=int, default=8, help="TCP intruder connections")
    ap.add_argument("--reconnect-ms", type=float, default=10.0,
                    help="an intruder reconnects this long after its connection closed")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="the plant's SCHED_FIFO priority (0: normal scheduling)")
    ap.add_argument("--json", help="write every run's figures to this file")
    # the intruder's own process
    ap.add_argument("--intruder", choices=["idle", "garbage", "zenoh"], help=argparse.SUPPRESS)
    ap.add_argument("--target", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.intruder:
        return intruder_main(args)
    names = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or not names:
        ap.error(f"unknown scenario(s) {unknown}; choose from {', '.join(SCENARIOS)}")
    if not 1 <= args.rounds <= 20 or not 1 <= args.duration <= 600 or not 1 <= args.clients <= 64:
        ap.error("need 1 <= rounds <= 20, 1 <= duration <= 600, 1 <= clients <= 64")
    load0 = os.getloadavg()
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}; "
          f"{len(names)} scenarios x {args.rounds} rounds x {args.duration:.0f} s", flush=True)
    results: dict[str, list[dict]] = {n: [] for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.rounds):
            order = names[rnd % len(names):] + names[:rnd % len(names)]
            for name in order:
                r = run_scenario(name, args, Path(tmp), seed=1000 * rnd + len(results[name]))
                results[name].append(r)
                print(f"round {rnd + 1} {name:<15} p50 {r['p50']:6.1f} p99 {r['p99']:7.1f} "
                      f"p99.9 {r['p999']:8.1f} µs  overruns {r['overruns']}/{r['ticks']}  "
                      f"watchdog {r['watchdog']:.3f}  ctrl commands {r['ctrl_commands']}  "
                      f"rejected {sum(r['plant_rejected'].values())}  "
                      f"refused {r['link']['refused']}", flush=True)
    report(results)
    load1 = os.getloadavg()
    print(f"\nload average at start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, at end "
          f"{load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}; plant scheduling: "
          f"{next(iter(results.values()))[0]['realtime']['scheduler']}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
