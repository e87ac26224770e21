"""The paper's design method (Sections II–III) as a library: `run_design` and its parts.

- `hil.design.rtt`: the shifted-gamma RTT model (`fit_shifted_gamma`, `default_model`).
- `hil.design.pid`: ki maximisation under the Ms constraint (`design_pid`).
- `hil.design.margins`, `hil.design.robust`, `hil.design.twodof`: analysis and the 2DOF parts.
- `hil.design.run`: `run_design(...) -> DesignResult` (`hil.design.result`).
- `hil.design.config`, `hil.commands.design`: the session TOML and `hil design`.

`run_design` and `DesignResult` are imported lazily, so `import hil.design.rtt` (used on
recorded RTTs by processes that must not load the plant model) does not pull in
`hil.plant`.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DesignResult", "run_design"]


def __getattr__(name: str) -> Any:
    if name == "run_design":
        from hil.design.run import run_design

        return run_design
    if name == "DesignResult":
        from hil.design.result import DesignResult

        return DesignResult
    raise AttributeError(f"module 'hil.design' has no attribute {name!r}")
