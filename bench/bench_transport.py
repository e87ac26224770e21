"""Wire cost and transport round trip, against baselines measured in the same run.

1. Wire: encode and decode of STATE and COMMAND (with and without a key), against packing and
   unpacking the same fields with one bare `struct.Struct` (the floor for any Python codec).
2. Round trip as the nodes use it, two processes on 127.0.0.1: this process (the plant) encodes
   a STATE and sends it through `open_link`; the child (the controller) receives it, decodes it,
   encodes the COMMAND that echoes it and sends it back; the plant receives and decodes it.
   Baselines, same frame sizes, no codec:
   - ``tcp-raw``: a minimal Python TCP ping-pong, TCP_NODELAY, blocking recv, two processes;
   - ``zenoh-raw``: zenoh's z_ping / z_pong (ping: default FIFO handler and `recv()`; pong: a
     callback that re-publishes the payload), peer mode over loopback, express on both sides.
   Kinds are interleaved over several rounds so that the machine's noise hits all alike.

Run: ``.venv/bin/python bench/bench_transport.py [--rounds 3] [--samples 1500]``.
Prints medians and p99 (µs) and each link's ratio to its baseline (target <= 1.5).
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time
import timeit

from hil.link import free_tcp_port, open_link
from hil.protocol import wire

STATE_SIZE = wire.FRAME_SIZES[wire.FrameType.STATE]
COMMAND_SIZE = wire.FRAME_SIZES[wire.FrameType.COMMAND]
KEY = bytes(range(32))
TIMEOUT_S = 5.0
# "-raw": the baseline; "-link": open_link with prebuilt frames (transport only); bare name:
# open_link with encode/decode on both sides, as the nodes use it.
KINDS = ("tcp-raw", "tcp-link", "tcp", "zenoh-raw", "zenoh-link", "zenoh")
BASELINE = {"tcp": "tcp-raw", "tcp-link": "tcp-raw", "zenoh": "zenoh-raw",
            "zenoh-link": "zenoh-raw"}




def zenoh_config(listen: str | None, connect: str | None):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    conf.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return conf


# --- 1. wire cost ---------------------------------------------------------------------------

def bench_wire(repeat: int = 5, number: int = 20000) -> None:
    s = wire.State(1, time.time_ns(), 0.05, 0, 0, 0.01, 2e6, 0.1, 0.1, session=7)
    c = wire.Command(2, time.time_ns(), 0.3, 1, s.stamp_ns, session=7)
    sb, cb, sbk, cbk = s.encode(), c.encode(), s.encode(KEY), c.encode(KEY)
    dec, deck = wire.Decoder(), wire.Decoder(KEY)
    bare = wire._FULL[wire.FrameType.STATE]
    fields = bare.unpack(sb)
    cases = {
        "baseline: struct pack STATE": lambda: bare.pack(*fields),
        "baseline: struct unpack STATE": lambda: bare.unpack(sb),
        "STATE encode": s.encode,
        "STATE decode": lambda: dec.decode(sb),
        "COMMAND encode": c.encode,
        "COMMAND decode": lambda: dec.decode(cb),
        "STATE encode+HMAC": lambda: s.encode(KEY),
        "STATE decode+verify": lambda: deck.decode(sbk),
        "COMMAND encode+HMAC": lambda: c.encode(KEY),
        "COMMAND decode+verify": lambda: deck.decode(cbk),
    }
    print("wire codec (µs per call, median of", repeat, "x", number, ")")
    base = None
    for name, fn in cases.items():
        t = statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6
        if name.startswith("baseline: struct unpack"):
            base = t
        ratio = "" if base is None or name.startswith("baseline") else f"  {t / base:5.1f}x unpack"
        print(f"  {name:28s} {t:7.2f}{ratio}")
    rt = sum(statistics.median(timeit.repeat(f, number=number, repeat=repeat)) / number * 1e6
             for f in (s.encode, lambda: dec.decode(sb), c.encode, lambda: dec.decode(cb)))
    print(f"  one round trip's codec work (2 encodes + 2 decodes): {rt:.1f} µs "
          f"= {rt / 500 * 100:.2f} % of a 500 µs tick")


# --- 2. round trips: the child (controller / pong) side -------------------------------------

def recv_exact(sock: socket.socket, n: int, buf: bytearray) -> None:
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:n])
        if k == 0:
            raise ConnectionError("peer closed")
        got += k


def child(kind: str, endpoint: str) -> None:
    """Echo until the parent goes away (or terminates us)."""
    if kind == "tcp-raw":
        host, port = endpoint.rsplit(":", 1)
        sock = socket.create_connection((host, int(port)))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        reply = bytes(COMMAND_SIZE)
        buf = bytearray(STATE_SIZE)
        try:
            while True:
                recv_exact(sock, STATE_SIZE, buf)
                sock.sendall(reply)
        except ConnectionError:
            sock.close()
    elif kind == "zenoh-raw":
        import zenoh

        reply = bytes(COMMAND_SIZE)
        with zenoh.open(zenoh_config(None, endpoint)) as session:
            pub = session.declare_publisher("bench/pong", express=True)
            session.declare_subscriber("bench/ping", lambda sample: pub.put(reply))
            time.sleep(300)  # until the parent terminates us
    else:
        transport, _, variant = kind.partition("-")
        with open_link(transport, "controller", connect=endpoint) as link:
            dec = wire.Decoder()
            seq = 0
            canned = wire.Command(1, time.time_ns(), 0.1, 1, 1).encode()
            while True:
                frame = link.recv(TIMEOUT_S * 4)
                if frame is None:
                    return
                if variant == "link":
                    link.send(canned)
                    continue
                st = dec.decode(frame)
                seq = wire.next_seq(seq)
                link.send(wire.Command(seq, time.time_ns(), 0.1, st.seq, st.stamp_ns).encode())


# --- 2. round trips: the parent (plant / ping) side -----------------------------------------

def spawn(kind: str, endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--child", kind, "--endpoint", endpoint])


def measure(kind: str, warmup: int, samples: int) -> list[int]:
    total = warmup + samples
    rtts: list[int] = []
    if kind == "tcp-raw":
        srv = socket.create_server(("127.0.0.1", 0))
        proc = spawn(kind, f"127.0.0.1:{srv.getsockname()[1]}")
        sock, _ = srv.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        out = bytes(STATE_SIZE)
        buf = bytearray(COMMAND_SIZE)
        for i in range(total):
            t0 = time.perf_counter_ns()
            sock.sendall(out)
            recv_exact(sock, COMMAND_SIZE, buf)
            if i >= warmup:
                rtts.append(time.perf_counter_ns() - t0)
        sock.close()
        srv.close()
    elif kind == "zenoh-raw":
        import zenoh

        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        with zenoh.open(zenoh_config(ep, None)) as session:
            sub = session.declare_subscriber("bench/pong")
            pub = session.declare_publisher("bench/ping", express=True)
            proc = spawn(kind, ep)
            end = time.monotonic() + 30
            while not pub.matching_status.matching and time.monotonic() < end:
                time.sleep(0.01)
            time.sleep(0.2)  # the pong's publisher must be matched too
            out = bytes(STATE_SIZE)
            for i in range(total):
                t0 = time.perf_counter_ns()
                pub.put(out)
                sub.recv()
                if i >= warmup:
                    rtts.append(time.perf_counter_ns() - t0)
    else:
        transport, _, variant = kind.partition("-")
        ep = (f"127.0.0.1:{free_tcp_port()}" if transport == "tcp"
              else f"tcp/127.0.0.1:{free_tcp_port()}")
        canned = wire.State(1, time.time_ns(), 0.05).encode()
        with open_link(transport, "plant", listen=ep) as link:
            proc = spawn(kind, ep)
            end = time.monotonic() + 30
            while not link.connected and time.monotonic() < end:
                link.recv(0.01)
            time.sleep(0.2)
            dec = wire.Decoder()
            seq = 0
            for i in range(total):
                t0 = time.perf_counter_ns()
                if variant == "link":
                    link.send(canned)
                    frame = link.recv(TIMEOUT_S if i >= warmup else 0.5)
                    if frame is None and i >= warmup:
                        raise SystemExit(f"{kind}: no reply within {TIMEOUT_S} s")
                    if i >= warmup:
                        rtts.append(time.perf_counter_ns() - t0)
                    continue
                seq = wire.next_seq(seq)
                link.send(wire.State(seq, time.time_ns(), 0.05, 0, 0, 0.01, 2e6, 0.1,
                                     0.1).encode())
                frame = link.recv(TIMEOUT_S if i >= warmup else 0.5)
                if frame is None and i < warmup:
                    continue  # the child's reply key may not be matched yet
                if frame is None:
                    raise SystemExit(f"{kind}: no reply to seq {seq} within {TIMEOUT_S} s")
                cmd = dec.decode(frame)
                if cmd.echo_seq != seq:
                    raise SystemExit(f"{kind}: reply echoes {cmd.echo_seq}, expected {seq}")
                if i >= warmup:
                    rtts.append(time.perf_counter_ns() - t0)
    proc.terminate()
    proc.wait(timeout=60)
    return rtts


def pct(xs: list[int], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] / 1e3


def bench_round_trips(rounds: int, samples: int, warmup: int) -> None:
    results: dict[str, list[int]] = {k: [] for k in KINDS}
    per_round: dict[str, list[float]] = {k: [] for k in KINDS}
    for r in range(rounds):
        for kind in KINDS if r % 2 == 0 else reversed(KINDS):
            rtts = measure(kind, warmup, samples)
            results[kind] += rtts
            per_round[kind].append(statistics.median(rtts) / 1e3)
    print(f"\nround trip STATE -> COMMAND, {rounds} rounds x {samples} samples "
          f"(after {warmup} warm-up), µs")
    print(f"  {'kind':10s} {'median':>8s} {'p99':>8s}   per-round medians")
    for kind in KINDS:
        xs = results[kind]
        rounds_s = " ".join(f"{m:6.1f}" for m in per_round[kind])
        print(f"  {kind:10s} {statistics.median(xs) / 1e3:8.1f} {pct(xs, 0.99):8.1f}   "
              f"{rounds_s}")
    print("\nratio to the baseline (target <= 1.5 for tcp and zenoh as the nodes use them)")
    for kind, base in BASELINE.items():
        med = statistics.median(results[kind]) / statistics.median(results[base])
        p99 = pct(results[kind], 0.99) / pct(results[base], 0.99)
        paired = [a / b for a, b in zip(per_round[kind], per_round[base], strict=True)]
        print(f"  {kind:10s} / {base:10s} median {med:4.2f}  p99 {p99:4.2f}  "
              f"per-round median ratios {' '.join(f'{x:4.2f}' for x in paired)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--samples", type=int, default=1500)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--child", choices=KINDS, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.endpoint)
        return
    bench_wire()
    bench_round_trips(args.rounds, args.samples, args.warmup)


if __name__ == "__main__":
    main()
