"""A link whose back-end runs in a helper process: the plant's link, so that its tick makes no
call into a transport at all.

Measured on this 2-core machine from the plant's SCHED_FIFO tick on its own CPU:

- zenoh: a `put` waits on zenoh's runtime threads, 20 µs at the median and, when their CPU is
  busy, 1.06 ms at p99 (a FIFO thread waiting for SCHED_OTHER threads: a priority inversion);
  giving those threads SCHED_FIFO cut the tail but not the hand-off;
- tcp over loopback: `send` runs the receiver's whole TCP input path in the sender's context,
  33 µs at the median;
- waking a thread on the other CPU (an eventfd write) costs 13 µs at the median here, the
  inter-processor interrupt of a virtual machine.

`ProcessLink` moves the back-end into a helper process (`python -m hil.link.process`) and
exchanges frames with it through two rings in shared memory (`hil.recording.ring`): `send`
writes one slot, `recv(0)` reads the inbound ring, and neither wakes anything. The helper, in a
loop of its own every `poll_s` (0.25 ms, half a plant tick), sends what was written; it waits
for inbound frames in between (a socket's select; zenoh hands them over on its own thread), so
an inbound frame reaches the ring at once and an outbound one waits at most `poll_s`. It
publishes `peers` at once and the link's counters and `connected` 20 times a second, in the
file's user words. (A 0.1 ms poll that also polled inbound cost the helper 17 % of a CPU in a
compose session, on the CPU that netem and the controller share.)

What a node asks of the link besides frames is forwarded: `vouch` as a counter word,
`set_admission` (with the key) and `drop_peer` as lines on a pipe, so no key is written to any
file. The helper services its link only once the caller first receives (a "go" on the pipe), so
that a rule the caller sets while it starts (admission) holds from the first connection on. It
ends when the caller closes the link or dies.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from typing import Any, ClassVar

from hil.core.errors import ConfigError, TransportError
from hil.link.base import Link, LinkCounters
from hil.protocol import wire
from hil.recording.ring import FRAME_SLOT, FrameReader, FrameWriter, RingFile

log = logging.getLogger(__name__)

_OUT, _IN = "out", "in"
_CAPACITY = 4096  # frames per direction: 2 s of a 2 kHz stream
# user words of the ring file: what the helper reports, and the caller's vouch count
_U_READY, _U_CONNECTED, _U_PEERS, _U_VOUCH = 0, 1, 2, 3
_U_COUNTERS = 8  # then LinkCounters' fields in order
_FIELDS = tuple(LinkCounters.__dataclass_fields__)



class ProcessLink(Link):
    """A `Link` of back-end `inner` running in a helper process.

    Parameters
    ----------
    inner : str
        The transport the helper opens (a registry name: "tcp", "zenoh", a plug-in).
    role, listen, connect, options
        As for `open_link(inner, ...)`; options must be JSON values.
    cpus : set of int, optional
        CPUs the helper may use (the ones the real-time loop does not).
    poll_s : float
        How often the helper looks for frames both ways.
    start_timeout_s : float
        How long the helper may take to open its link.
    """

    name: ClassVar[str] = "process"

    def __init__(self, inner: str, role: str, *, listen: Any = None, connect: Any = None,
                 cpus: set[int] | frozenset[int] | None = None, poll_s: float = 2.5e-4,
                 start_timeout_s: float = 30.0, newest_only: bool = False,
                 **options: Any) -> None:
        # newest_only is applied here, on this side of the ring (the helper forwards all)
        super().__init__(role, newest_only=newest_only)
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
        self._live = True
        self._w_peers = self._file.user(_U_PEERS)
        self._w_vouch = self._file.user(_U_VOUCH)
        self._vouches = 0
        self._going = False
        control_r, self._control = os.pipe()
        os.set_inheritable(control_r, True)
        argv = [sys.executable, "-m", "hil.commands.link_process", str(self._file.path),
                str(control_r), spec]
        # SCHED_OTHER from the first instruction, whatever the calling thread runs under, and
        # in a session of its own: a terminal's Ctrl-C goes to the caller, which then closes
        # the link; the helper ends with it (or when it sees the caller gone).
        try:
            self._pid = os.posix_spawn(sys.executable, argv, dict(os.environ), setsid=True,
                                       scheduler=(os.SCHED_OTHER, os.sched_param(0)),
                                       file_actions=[(os.POSIX_SPAWN_OPEN, 0, os.devnull,
                                                      os.O_RDONLY, 0)])
        finally:
            os.close(control_r)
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
        self._out.write(frame)  # a full ring counts the frame in its `dropped`

    def _recv(self, timeout_s: float | None) -> bytes | None:
        if not self._going:
            self._going = True
            self._tell({"go": True})
        frame = self._in.take()
        if frame is None and timeout_s != 0:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while (frame := self._in.take()) is None:
                if self._closed or (deadline is not None and time.monotonic() >= deadline):
                    break
                time.sleep(0.0005)
        self.peers = int(self._words[self._w_peers])
        return frame

    @property
    def counters(self) -> LinkCounters:
        """The real link's counters (read from the helper when asked, not on every receive),
        and the frames the outbound ring had no room for."""
        c = self._counters
        if getattr(self, "_live", False):  # after close: the last ones read
            w, base = self._words, self._file.user(_U_COUNTERS)
            for i, name in enumerate(_FIELDS):
                setattr(c, name, int(w[base + i]))
            c.dropped += self._out.dropped
        return c

    @counters.setter
    def counters(self, value: LinkCounters) -> None:
        self._counters = value

    @property
    def connected(self) -> bool:
        return not self._closed and bool(self._words[self._file.user(_U_CONNECTED)])

    def vouch(self) -> None:
        self._vouches += 1
        self._words[self._w_vouch] = self._vouches

    def set_admission(self, key: bytes | None) -> None:
        self._tell({"admission": key.hex() if key is not None else None})

    def drop_peer(self, reason: str) -> None:
        self._tell({"drop_peer": reason})

    def _tell(self, message: dict[str, Any]) -> None:
        os.write(self._control, (json.dumps(message) + "\n").encode())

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
        self.counters  # noqa: B018 - the last reading, kept for the caller's statistics
        self._live = False
        os.close(self._control)
        self._file.unlink()


# -- the helper process ------------------------------------------------------------------------

def serve(ring_path: str, control_fd: int, spec: dict[str, Any]) -> int:
    """Run the real link for a `ProcessLink` until the caller closes it or dies."""
    import threading

    from hil.core.rt import configure_realtime
    from hil.link.base import get_link_class, open_link

    configure_realtime(switch_interval_s=None)  # 1 ns timer slack: the poll wakes on time
    rf = RingFile.attach(ring_path)
    caller, w = rf.writer_pid, rf.words
    out, inbound = FrameReader(rf, _OUT), FrameWriter(rf, _IN)
    options = dict(spec["options"])
    if get_link_class(spec["inner"]).pushes:
        # Inbound frames go into the ring on the back-end's thread as they arrive, so that
        # the loop below need not poll for them (locked: zenoh may call back from more than
        # one thread).
        pushed = threading.Lock()

        def into_ring(frame: bytes) -> None:
            with pushed:
                inbound.write(frame)
        options["on_frame"] = into_ring
    link = open_link(spec["inner"], spec["role"], listen=spec["listen"],
                     connect=spec["connect"], **options)
    import gc

    gc.freeze()  # what start-up made stays out of every later collection (short pauses)
    poll_s = float(spec["poll_s"])
    os.set_blocking(control_fd, False)
    control = b""
    w[rf.user(_U_READY)] = 1
    base = rf.user(_U_COUNTERS)
    vouched = 0
    orphaned = False
    going = False
    next_check = 0.0
    peer = [link.peers, False]  # the peers seen, and whether the newest awaits our HELLO

    def publish_counters() -> None:
        for i, name in enumerate(_FIELDS):
            w[base + i] = getattr(link.counters, name)

    try:
        while not rf.closed:
            try:
                control += os.read(control_fd, 65536)
            except BlockingIOError:
                pass
            while b"\n" in control:
                line, control = control.split(b"\n", 1)
                message = json.loads(line)
                if "drop_peer" in message:  # what the caller sent before it goes first
                    _send_out(link, out, peer)
                going = _apply(link, message) or going
            if not going:
                time.sleep(poll_s)
                continue
            _send_out(link, out, peer)
            if int(w[rf.user(_U_VOUCH)]) != vouched:
                vouched = int(w[rf.user(_U_VOUCH)])
                link.vouch()
            # Wait up to poll_s for an inbound frame (a socket's select; for a back-end whose
            # frames arrive above, a sleep): inbound frames reach the ring at once, outbound
            # ones wait at most poll_s.
            if link.on_frame is not None:
                time.sleep(poll_s)
            else:
                frame = link.recv(poll_s)
                while frame is not None:
                    inbound.write(frame)
                    frame = link.recv(0)
            w[rf.user(_U_PEERS)] = link.peers  # at once: the caller's new-peer rule reads it
            now = time.monotonic()
            if now >= next_check:  # the slow things, 20 times a second
                next_check = now + 0.05
                w[rf.user(_U_CONNECTED)] = int(link.connected)
                publish_counters()
                if not _alive(caller):
                    orphaned = True
                    break
    finally:
        publish_counters()  # the last ones: the caller reads them after we exit
        link.close()
        rf.unlink() if orphaned else rf.close()
    return 0


def _send_out(link: Link, out: FrameReader, peer: list[Any]) -> None:
    """Send what the caller wrote. A new peer hears nothing before the caller's HELLO (P-26):
    the STATEs the caller wrote before it saw the peer are dropped."""
    connected = None  # asked once per pass, and only when there is a STATE to send
    while (frame := out.take()) is not None:
        if link.peers != peer[0]:
            peer[0], peer[1] = link.peers, True
        ftype = frame[3]
        # no STATE to a peer awaiting the HELLO, nor to none (a TCP client's `send` would
        # connect for it, and the new peer would hear it first)
        if ftype == wire.FrameType.STATE:
            if connected is None:
                connected = link.connected
            if peer[1] or not connected:
                link.counters.dropped += 1
                continue
        peer[1] = peer[1] and ftype != wire.FrameType.HELLO
        link.send(bytes(frame))


def _apply(link: Link, message: dict[str, Any]) -> bool:
    """Apply one message of the caller's; True for its "go"."""
    if "admission" in message:
        key = message["admission"]
        link.set_admission(bytes.fromhex(key) if key is not None else None)
    if "drop_peer" in message:
        link.drop_peer(str(message["drop_peer"]))
    return bool(message.get("go"))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
