"""A link whose back-end runs in a helper process: for a real-time loop whose transport has
threads of its own.

A zenoh `put` from the plant's tick waits on zenoh's runtime threads: measured on this 2-core
machine with those threads on the other CPU, 20 µs at the median and, when that CPU is busy,
1.06 ms at p99 (a SCHED_FIFO tick waiting for SCHED_OTHER threads: a priority inversion);
giving those threads SCHED_FIFO cut the tail but not the hand-off. `ProcessLink` moves the
whole back-end into a helper process (`python -m hil.transport.process`) and exchanges frames
with it through two rings in shared memory (`hil.recording.ring`): `send` writes one slot,
`recv(0)` reads the inbound ring. The tick makes no call into the back-end, shares no lock or
thread with it, and wakes nothing: waking a thread on the other CPU costs 13 µs at the median
here (an eventfd write, measured: the inter-processor interrupt of a virtual machine), so the
helper looks at the outbound ring on its own timer, every `poll_s` (0.1 ms), which adds that
much at most to a frame's way out.

The helper opens the real link, sends what the caller wrote, receives into the inbound ring,
and publishes the link's counters, `connected` and `peers` in the file's user words. It ends
when the caller closes the link or dies.

Slot policies (`set_admission`, `drop_peer`, `vouch`) are not forwarded: use it for back-ends
that have no peer slot (zenoh, or a plug-in like it), not for tcp, whose in-process link makes
no thread hand-off at all.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from typing import Any, ClassVar

from hil.errors import ConfigError, TransportError
from hil.recording.ring import FRAME_SLOT, FrameReader, FrameWriter, RingFile
from hil.transport.base import Link, LinkCounters

log = logging.getLogger(__name__)

_OUT, _IN = "out", "in"
_CAPACITY = 4096  # frames per direction: 2 s of a 2 kHz stream
# user words of the ring file: what the helper reports
_U_READY, _U_CONNECTED, _U_PEERS = 0, 1, 2
_U_COUNTERS = 8  # then LinkCounters' fields in order
_FIELDS = tuple(LinkCounters.__dataclass_fields__)


class ProcessLink(Link):
    """A `Link` of back-end `inner` running in a helper process.

    Parameters
    ----------
    inner : str
        The transport the helper opens (a registry name, e.g. "zenoh").
    role, listen, connect, options
        As for `open_link(inner, ...)`; options must be JSON values.
    cpus : set of int, optional
        CPUs the helper may use (the ones the real-time loop does not).
    poll_s : float
        How often the helper looks for frames to send.
    start_timeout_s : float
        How long the helper may take to open its link.
    """

    name: ClassVar[str] = "process"

    def __init__(self, inner: str, role: str, *, listen: Any = None, connect: Any = None,
                 cpus: set[int] | frozenset[int] | None = None, poll_s: float = 1e-4,
                 start_timeout_s: float = 30.0, **options: Any) -> None:
        super().__init__(role)
        self.inner = inner
        if not 0 < poll_s <= 0.1:
            raise ConfigError(f"process link: poll_s={poll_s} must be in (0, 0.1] s")
        try:
            spec = json.dumps({"inner": inner, "role": role, "listen": listen,
                               "connect": connect, "options": options, "poll_s": poll_s})
        except TypeError as exc:
            raise ConfigError(f"process link: options must be JSON values ({exc})") from None
        self._file = RingFile.create([(_OUT, FRAME_SLOT, _CAPACITY),
                                      (_IN, FRAME_SLOT, _CAPACITY)], name=f"link-{role}")
        self._out = FrameWriter(self._file, _OUT)
        self._in = FrameReader(self._file, _IN)
        self._words = self._file.words
        argv = [sys.executable, "-m", "hil.transport.process", str(self._file.path), spec]
        # SCHED_OTHER from the first instruction, whatever the calling thread runs under.
        # In a session of its own: a terminal's Ctrl-C goes to the caller, which then closes
        # the link; the helper ends with it (or when it sees the caller gone).
        self._pid = os.posix_spawn(sys.executable, argv, dict(os.environ), setsid=True,
                                   scheduler=(os.SCHED_OTHER, os.sched_param(0)),
                                   file_actions=[(os.POSIX_SPAWN_OPEN, 0, os.devnull,
                                                  os.O_RDONLY, 0)])
        if cpus:
            try:
                os.sched_setaffinity(self._pid, cpus)
            except OSError as exc:
                log.warning("process link: cannot place its helper on CPUs %s: %s",
                            sorted(cpus), exc)
        deadline = time.monotonic() + start_timeout_s
        while not self._words[self._file.user(_U_READY)]:
            if self._exited():
                self._cleanup()
                raise TransportError(f"the {inner} link's helper process failed to open the "
                                     f"link (see its error above)")
            if time.monotonic() > deadline:
                self._cleanup()
                raise TransportError(f"the {inner} link's helper process did not open the "
                                     f"link within {start_timeout_s:g} s")
            time.sleep(0.005)

    def _exited(self) -> bool:
        try:
            pid, _ = os.waitpid(self._pid, os.WNOHANG)
        except ChildProcessError:
            return True
        return pid != 0

    # -- the caller's side ---------------------------------------------------------------------
    def send(self, frame: bytes) -> None:
        self._check_outgoing(frame)
        if self._out.write(frame):
            self.counters.sent += 1
        else:
            self.counters.dropped += 1

    def _recv(self, timeout_s: float | None) -> bytes | None:
        frame = self._in.take()
        if frame is not None or timeout_s == 0:
            self._sync_counters()
            return frame
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while (frame := self._in.take()) is None:
            if self._closed or (deadline is not None and time.monotonic() >= deadline):
                break
            time.sleep(0.0005)
        self._sync_counters()
        return frame

    def _sync_counters(self) -> None:
        w, rf = self._words, self._file
        self.peers = int(w[rf.user(_U_PEERS)])
        c = self.counters
        base = rf.user(_U_COUNTERS)
        # what the helper counts (arrivals) comes from it; what the caller counts stays
        c.received = int(w[base + _FIELDS.index("received")])
        c.rejected = int(w[base + _FIELDS.index("rejected")])
        c.reconnects = int(w[base + _FIELDS.index("reconnects")])
        c.discarded = int(w[base + _FIELDS.index("discarded")])

    @property
    def connected(self) -> bool:
        return not self._closed and bool(self._words[self._file.user(_U_CONNECTED)])

    @property
    def helper_pid(self) -> int:
        return self._pid

    def _close(self) -> None:
        self._file.mark_closed()
        deadline = time.monotonic() + 10.0
        while not self._exited():
            if time.monotonic() > deadline:
                os.kill(self._pid, 9)
                break
            time.sleep(0.01)
        self._cleanup()

    def _cleanup(self) -> None:
        self._file.unlink()


# -- the helper process ------------------------------------------------------------------------

def serve(ring_path: str, spec: dict[str, Any]) -> int:
    """Run the real link for a `ProcessLink` until the caller closes it or dies."""
    from hil.rt import configure_realtime
    from hil.transport.base import open_link

    configure_realtime(switch_interval_s=None)  # 1 ns timer slack: the poll wakes on time
    rf = RingFile.attach(ring_path)
    caller = rf.writer_pid
    w = rf.words
    link = open_link(spec["inner"], spec["role"], listen=spec["listen"],
                     connect=spec["connect"], **spec["options"])
    out, inbound = FrameReader(rf, _OUT), FrameWriter(rf, _IN)
    stop = threading.Event()

    poll_s = float(spec["poll_s"])

    def sender() -> None:
        # On its own timer (module docstring): sends everything written so far.
        while not stop.is_set():
            time.sleep(poll_s)
            while (frame := out.take()) is not None:
                link.send(bytes(frame))
            if rf.closed:
                stop.set()

    thread = threading.Thread(target=sender, name="process-link-send", daemon=True)
    thread.start()
    w[rf.user(_U_READY)] = 1
    base = rf.user(_U_COUNTERS)
    orphaned = False
    try:
        while not stop.is_set() and not rf.closed:
            frame = link.recv(0.05)
            if frame is not None:
                inbound.write(frame)
                while (frame := link.recv(0)) is not None:
                    inbound.write(frame)
            w[rf.user(_U_CONNECTED)] = int(link.connected)
            w[rf.user(_U_PEERS)] = link.peers
            for i, name in enumerate(_FIELDS):
                w[base + i] = getattr(link.counters, name)
            if not _alive(caller):
                orphaned = True
                break
    finally:
        stop.set()
        thread.join(timeout=2.0)
        link.close()
        rf.unlink() if orphaned else rf.close()
    return 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.transport.process")
    p.add_argument("ring")
    p.add_argument("spec")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    try:
        return serve(args.ring, json.loads(args.spec))
    except Exception as exc:  # reported on stderr: the caller's start-up fails with it
        print(f"hil process link: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
