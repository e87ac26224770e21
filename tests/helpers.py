"""Real node processes for tests: started, waited for, and read back, on a loaded machine too.

`Node(args)` runs ``python -m ARGS --status`` and collects its stdout lines on a thread.
`ready()` waits for the node's first status line (printed from its running loop, after its
link is open), instead of sleeping a guessed while: a start-up that takes longer on a busy
host (imports, the model kernel, the recorder and link helper processes) then changes no
test's outcome.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any


class Node:
    """A node process under test. Every one started is in `started`: tests/conftest.py ends
    whatever a test left running (a failed assertion before `end()`), so none outlives it."""

    started: list[Node] = []

    def __init__(self, args: list[str], *, env: dict[str, str] | None = None,
                 status: bool = True) -> None:
        self.args = args
        Node.started.append(self)
        argv = [sys.executable, "-m", *args, *(["--status"] if status else [])]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env if env is not None else dict(os.environ))
        self.lines: list[str] = []
        self.err: list[str] = []
        self._status = threading.Event()
        self._threads = [threading.Thread(target=self._read, daemon=True),
                         threading.Thread(target=self._read_err, daemon=True)]
        for t in self._threads:
            t.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            if line.startswith("{") and '"node"' in line and '"final"' not in line:
                self._status.set()

    def _read_err(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def ready(self, timeout_s: float = 120.0) -> Node:
        """Wait until the node reports from its running loop; fail if it exits first."""
        deadline = time.monotonic() + timeout_s
        while not self._status.wait(0.05):
            if self.proc.poll() is not None:
                self._join()
                raise AssertionError(f"{self.args} exited with {self.proc.returncode} before "
                                     f"running: {self.stderr[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.args} did not come up in {timeout_s} s")
        return self

    def status(self) -> dict[str, Any]:
        """The newest status line (empty before the first)."""
        for line in reversed(self.lines):
            if line.startswith("{") and '"final"' not in line:
                return json.loads(line)
        return {}

    def until(self, check: Any, timeout_s: float = 120.0) -> Node:
        """Wait until `check(status)` holds (a status line comes every 0.25 s)."""
        deadline = time.monotonic() + timeout_s
        while not check(self.status()):
            if self.proc.poll() is not None:
                self._join()
                raise AssertionError(f"{self.args} exited with {self.proc.returncode}: "
                                     f"{self.stderr[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.args}: condition not reached in {timeout_s} s; "
                                     f"last status {self.status()}")
            time.sleep(0.05)
        return self

    def _join(self) -> None:
        for t in self._threads:
            t.join(timeout=10)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    def wait(self, timeout_s: float = 120.0) -> int:
        code = self.proc.wait(timeout=timeout_s)
        self._join()
        return code

    def final(self, timeout_s: float = 120.0, *, check: bool = True) -> dict[str, Any]:
        """Wait for the node to end; its closing statistics."""
        code = self.wait(timeout_s)
        if check:
            assert code == 0, f"{self.args} exited with {code}: {self.stderr[-3000:]}"
        for line in reversed(self.lines):
            if '"final"' in line:
                return json.loads(line)["final"]
        raise AssertionError(f"{self.args} printed no final statistics: {self.stderr[-3000:]}")

    def end(self, timeout_s: float = 120.0) -> dict[str, Any]:
        """Stop a node started with ``--duration 0`` (SIGINT, as Ctrl-C) and return its closing
        statistics: a test ends the node after its peer is done, however long the peer took
        to start on a loaded host."""
        self.signal(signal.SIGINT)
        return self.final(timeout_s)

    def signal(self, sig: int) -> int:
        """Send `sig`; returns the wall-clock time it was sent (ns)."""
        self.proc.send_signal(sig)
        return time.time_ns()

    def kill(self) -> int:
        t = self.signal(signal.SIGKILL)
        self.wait()
        return t

    def stop(self) -> None:
        """For `finally`: end it whatever state it is in."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.wait()


def collect_frames(link: Any, n: int, timeout_s: float = 10.0,
                   poll_s: float = 0.005) -> list[tuple[bytes, int]]:
    """Up to `n` frames from `link`, each with its wall-clock arrival (ns), within `timeout_s`."""
    out: list[tuple[bytes, int]] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        f = link.recv(poll_s)
        if f is not None:
            out.append((f, time.time_ns()))
    return out
