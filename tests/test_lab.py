"""`hil lab`: three real processes over real sockets, recordings, summary.json and plots."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.recording.read import recording_info


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["zenoh", "tcp"])
def test_lab_session_writes_recordings_summary_and_plots(tmp_path: Path,
                                                         transport: str) -> None:
    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--transport", transport,
                        "--duration", "8", "--no-live", "--out", str(out), "--seed", "5",
                        "--delay", "gamma:shape=2,scale=0.01,loc=0.01"],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    for node in ("plant", "netem", "controller"):
        info = recording_info(out / f"{node}.mcap")  # finished files: they have a summary
        assert sum(info.message_counts.values()) > 0, node
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rtt"]["n"] > 300
    assert 0.015 < summary["rtt"]["mean_s"] < 0.06
    assert summary["timing"]["ticks"] > 8 * 2000 * 0.9
    assert summary["tracking"]["overshoot"] is not None
    assert summary["netem"]["n"] > 1000
    assert list(out.glob("*.png")), "no plots"
    # a fresh session key, never written out: the nodes ran authenticated
    for node in ("plant", "controller"):
        assert "signed and verified with the session key" in (out / f"{node}.log").read_text()
    assert json.loads((out / "session.json").read_text())["session"]["key"] == ""


@pytest.mark.parametrize(("argv", "message"), [
    (["--delay", "gamma:shap=2"], "--delay: spec 'gamma:shap=2': unknown parameter(s) shap"),
    (["--duration", "-5"], "--duration must be >= 0 s, got -5"),
    (["--profile", "square:0.1"], "--profile: profile spec 'square:0.1'"),
    (["--scenario", "paper-lan"], "--scenario: unknown scenario 'paper-lan'"),
])
def test_bad_input_is_one_error_before_anything_starts(tmp_path: Path, argv: list[str],
                                                       message: str) -> None:
    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--no-live", "--out", str(out),
                        *argv], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert message in p.stderr, p.stderr
    assert not out.exists()  # no half-made session folder


@pytest.mark.slow
def test_lab_over_tls_closes_the_loop_with_the_session_ca(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--tls", "--duration", "6",
                        "--no-live", "--out", str(out), "--seed", "5",
                        "--delay", "gamma:shape=2,scale=0.01,loc=0.01"],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rtt"]["n"] > 200  # commands came back through netem: the loop closed
    assert summary["tracking"]["overshoot"] is not None
    assert summary["netem"]["n"] > 1000
    assert {f.name for f in (out / "tls").iterdir()} == {
        "ca.pem", *(f"{n}.{x}" for n in ("plant", "netem", "controller") for x in ("pem", "key"))}
    for node in ("plant", "netem", "controller"):
        log = (out / f"{node}.log").read_text()
        assert "signed and verified with the session key" in log, node  # and the HMAC too
        if node == "plant":  # its link runs in a helper process, which logs only warnings
            assert "zenoh on tls/127.0.0.1:" in log
        else:
            assert "TLS on every link with mutual authentication (mTLS)" in log, node


def test_lab_tls_is_zenoh_only(tmp_path: Path) -> None:
    out = tmp_path / "lab"
    p = subprocess.run([sys.executable, "-m", "hil", "lab", "--tls", "--transport", "tcp",
                        "--no-live", "--out", str(out)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "--tls is TLS on zenoh links" in p.stderr, p.stderr
    assert not out.exists()
