"""What a user sees in an 80-column terminal: the tables fold, they are never cut (issue 16).

Rich cuts a cell it cannot fit with "…" unless the column folds; each command's real output
is read here at COLUMNS=80.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ENV = dict(os.environ, COLUMNS="80", LINES="50")


def hil(*args: str, cwd: Path) -> str:
    run = subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True,
                         text=True, env=ENV, cwd=cwd, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def assert_fits(text: str) -> None:
    assert text.strip(), "no output"
    long = [line for line in text.splitlines() if len(line) > 80]
    assert not long, long[:3]
    assert "…" not in text, [line for line in text.splitlines() if "…" in line][:3]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    d = tmp_path_factory.mktemp("c80")
    out = hil("sim", "--duration", "4", "--record", "s.mcap", cwd=d)
    return d, out


def test_sim_single_run(recording: tuple[Path, str]) -> None:
    _, out = recording
    assert "overshoot" in out
    assert_fits(out)


def test_sim_monte_carlo(tmp_path: Path) -> None:
    assert_fits(hil("sim", "--duration", "3", "--runs", "6", cwd=tmp_path))


def test_replay(recording: tuple[Path, str]) -> None:
    d, _ = recording
    out = hil("replay", "s.mcap", cwd=d)
    assert "RTT" in out and "first reference step" in out
    assert_fits(out)


def test_design(tmp_path: Path) -> None:
    out = hil("design", cwd=tmp_path)
    assert "shifted gamma" in out
    assert_fits(out)
