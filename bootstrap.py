#!/usr/bin/env python3
"""Set up a private virtual environment on first use, then run a command in it.

    python3 bootstrap.py lab [hil lab flags]     run a lab session
    python3 bootstrap.py test [pytest flags]     run the test suite
    python3 bootstrap.py hil ARGS                any other `hil` subcommand

Needs only Python 3.11 and pip. The environment lives in `.venv/` and is reinstalled when
pyproject.toml changes.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".installed-from"


def _ensure_env() -> None:
    wanted = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if STAMP.exists() and STAMP.read_text() == wanted:
        return
    if not (BIN / "python").exists():
        print(f"bootstrap: creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    print("bootstrap: installing the project and its dependencies", flush=True)
    subprocess.run(
        [str(BIN / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
         "-e", f"{ROOT}[dev,fmi]"],
        check=True,
    )
    STAMP.write_text(wanted)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"lab", "test", "hil"}:
        print(__doc__, file=sys.stderr)
        return 2
    _ensure_env()
    what, rest = argv[0], argv[1:]
    if what == "test":
        cmd = [str(BIN / "python"), "-m", "pytest", *rest]
        code = subprocess.run(cmd, cwd=ROOT).returncode
        if code == 5:  # pytest: no tests collected. That is a failure here, not a pass.
            print("bootstrap: pytest collected no tests", file=sys.stderr)
            return 1
        return code
    cmd = [str(BIN / "hil"), *(["lab"] if what == "lab" else []), *rest]
    return subprocess.run(cmd, cwd=ROOT).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
