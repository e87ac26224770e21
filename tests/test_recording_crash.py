"""Real processes: a writer killed with SIGKILL leaves a file `hil recover` makes readable with
everything up to about the last flush; SIGTERM and SIGINT leave a finished file."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.core.errors import RecordingError
from hil.recording import iter_messages, recover
from hil.recording.read import check_finished

# The writer: 2 kHz ticks, two topics per tick, prints the tick count every 500 ticks.
CHILD = r"""
import sys, time
from hil.recording import Recorder, install_signal_handlers
from hil.recording.topics import example_message

path, mode = sys.argv[1], sys.argv[2]
rec = Recorder(path, node="child", flush_interval_s=0.1).start()
if mode == "signals":
    install_signal_handlers(rec)
seq, t_next = 0, time.monotonic()
while True:
    stamp = time.time_ns()
    for topic in ("/plant/state", "/link/rtt"):
        rec.write(topic, example_message(topic, seq, stamp), publish_time_ns=stamp, sequence=seq)
    seq += 1
    if seq % 500 == 0:
        print(seq, flush=True)
    t_next += 0.0005
    delay = t_next - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""

TIMEOUT_S = 60


def _start(path: Path, mode: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_ticks(proc: subprocess.Popen, ticks: int) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        if int(line) >= ticks:
            return
    proc.wait(TIMEOUT_S)
    pytest.fail(f"writer exited early ({proc.returncode}): {proc.stderr.read()}")


def _seqs(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {"/plant/state": [], "/link/rtt": []}
    for m in iter_messages(path, list(out), log_time_order=False):
        out[m.topic].append(m.data["seq"])
    return out


def test_sigkill_then_recover_keeps_everything_up_to_the_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = _start(path, "plain")
    try:
        _wait_for_ticks(proc, 1000)
        # Wait until the periodic flush has put those 1000 ticks on disk (no explicit flush,
        # no close): recover the live file until it holds them.
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            report = recover(path, tmp_path / "live.mcap", overwrite=True)
            if report.messages.get("/plant/state", 0) >= 1000:
                break
            assert time.monotonic() < deadline, "periodic flush never reached the disk"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(TIMEOUT_S)
    assert proc.returncode == -signal.SIGKILL

    with pytest.raises(RecordingError, match="hil recover"):
        list(iter_messages(path))
    report = recover(path, tmp_path / "fixed.mcap")
    assert not report.had_footer
    seqs = _seqs(tmp_path / "fixed.mcap")
    for topic, got in seqs.items():
        assert len(got) >= 1000, topic
        assert got == list(range(len(got))), f"{topic} has gaps"
    assert abs(len(seqs["/plant/state"]) - len(seqs["/link/rtt"])) <= 1
    stats = [m.data for m in iter_messages(tmp_path / "fixed.mcap", "/recorder/stats")]
    assert stats and stats[-1]["dropped"] == 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_leaves_a_finished_file(tmp_path: Path, sig: int) -> None:
    path = tmp_path / "stopped.mcap"
    proc = _start(path, "signals")
    try:
        _wait_for_ticks(proc, 1000)
        proc.send_signal(sig)
        proc.wait(TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(TIMEOUT_S)
    if sig == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM
    else:  # an unhandled KeyboardInterrupt ends Python through SIGINT
        assert proc.returncode in (-signal.SIGINT, 130, 1)
    check_finished(path)
    seqs = _seqs(path)
    for topic, got in seqs.items():
        assert len(got) >= 1000 and got == list(range(len(got))), topic
    stats = [m.data for m in iter_messages(path, "/recorder/stats")]
    total = sum(1 for _ in iter_messages(path, log_time_order=False))
    assert stats[-1]["written"] == total - 1
    assert stats[-1]["dropped"] == 0


def test_install_signal_handlers_restores_the_previous_ones(tmp_path: Path) -> None:
    from hil.recording import Recorder, install_signal_handlers

    before = signal.getsignal(signal.SIGTERM)
    with Recorder(tmp_path / "r.mcap", node="n") as rec:
        restore = install_signal_handlers(rec)
        assert signal.getsignal(signal.SIGTERM) is not before
        restore()
    assert signal.getsignal(signal.SIGTERM) is before


def test_handler_closes_then_raises_in_this_process(tmp_path: Path) -> None:
    from hil.recording import Recorder, install_signal_handlers

    rec = Recorder(tmp_path / "r.mcap", node="n").start()
    restore = install_signal_handlers(rec)
    try:
        with pytest.raises(SystemExit) as exc:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler interrupts this
        assert exc.value.code == 128 + signal.SIGTERM
        assert not rec.running
        check_finished(tmp_path / "r.mcap")
    finally:
        restore()
