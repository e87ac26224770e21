"""What a recorded session says (`hil replay`, docs/replay.md), from its MCAP files alone.

- `hil.analysis.load`: the files read back and merged (`load_recordings`, `RecordedSession`);
- `hil.analysis.clocks`: each file's clock offset from the plant's, estimated and applied;
- `hil.analysis.sections`: tracking, RTT, netem, timing, events and watchdog, recorder drops;
- `hil.analysis.refit`: the design method on the fitted RTT model;
- `hil.analysis.resim`: the offline model on the recorded reference and delays;
- `hil.analysis.replay`: `analyse`, all of it into one `ReplayReport` (`hil.analysis.report`);
- `hil.analysis.export`: CSV tables and figures (`hil.analysis.plots`, `hil.analysis.tables`).

This package's face names the public parts; import them from here.
"""

from __future__ import annotations

from hil.analysis.export import figures, write_csv, write_plots
from hil.analysis.load import RecordedSession, load_recordings, resolve_paths
from hil.analysis.refit import refit_design
from hil.analysis.replay import analyse
from hil.analysis.report import ReplayReport
from hil.analysis.resim import HeldProfile, resimulate
from hil.analysis.sections import watchdog_episodes

__all__ = ["HeldProfile", "RecordedSession", "ReplayReport", "analyse", "figures",
           "load_recordings", "refit_design", "resimulate", "resolve_paths", "watchdog_episodes",
           "write_csv", "write_plots"]
