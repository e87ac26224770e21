"""The project's cylinder as an FMI 2.0 co-simulation FMU (pythonfmu): `export_cylinder`,
what `hil export-fmu` runs.

    hil export-fmu cylinder.fmu                          # the shipped parameter set
    hil export-fmu rig.fmu --params my_rig.toml --tick 0.001

The FMU runs `hil.plant.model.Cylinder` (`hil.plant.fmi.cylinder_slave`) in the importing
tool's Python, which must have this project installed (docs/fmi.md). `--params` sets the
start values of its parameters; `--tick` the model's fixed step, which is also the FMU's
DefaultExperiment stepSize.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from pathlib import Path

from hil.core.errors import ConfigError
from hil.plant.params import HydraulicParams

#: The map that ties the exported FMU to the plant's signals, one to one.
CYLINDER_MAP = """\
# The map of an FMU exported by `hil export-fmu` (docs/fmi.md)
valve = "u"
position = "position_m"
velocity = "velocity_m_s"
load_pressure = "load_pressure_pa"
spool = "spool"
"""


def export_cylinder(dest: str | Path, *, params: str | Path | None = None,
                    tick_s: float = 5e-4, substeps: int = 10,
                    initial_position_m: float = 0.05) -> Path:
    """Build the FMU at `dest` (a .fmu path); returns it."""
    try:
        from pythonfmu import FmuBuilder
    except ImportError:
        raise ConfigError("hil export-fmu needs pythonfmu: pip install 'hydraulic-hil[fmi]' "
                          "(or pip install pythonfmu)") from None
    from hil.plant.fmi import cylinder_slave

    dest = Path(dest)
    if dest.suffix != ".fmu":
        raise ConfigError(f"the FMU file must end in .fmu, got {dest}")
    if not (tick_s > 0 and math.isfinite(tick_s)):
        raise ConfigError(f"--tick must be a positive number of seconds, got {tick_s!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ConfigError(f"--substeps must be a positive integer, got {substeps!r}")
    p = HydraulicParams.load(params)  # validated here: a bad set never becomes an FMU
    if not 0 <= initial_position_m <= p.stroke:
        raise ConfigError(f"--initial-position {initial_position_m!r} m is outside the stroke "
                          f"0..{p.stroke} m")
    with tempfile.TemporaryDirectory(prefix="hil-export-fmu-") as tmp:
        work = Path(tmp)
        script = work / "cylinder_slave.py"
        shutil.copyfile(cylinder_slave.__file__, script)
        # The start values of the solver parameters, read by the slave from its resources
        # both when pythonfmu writes the model description and when the FMU runs.
        solver = work / cylinder_slave.SOLVER_RESOURCE
        solver.write_text(json.dumps({"tick_s": float(tick_s), "substeps": int(substeps),
                                      "initial_position_m": float(initial_position_m)}))
        params_file = work / cylinder_slave.PARAMS_RESOURCE
        if params is None:
            from importlib import resources

            params_file.write_text(resources.files("hil.data").joinpath(
                "hydraulic_default.toml").read_text())
        else:
            shutil.copyfile(params, params_file)
        dest.parent.mkdir(parents=True, exist_ok=True)
        out = FmuBuilder.build_FMU(script, dest=dest, project_files=[params_file, solver])
    return Path(out)
