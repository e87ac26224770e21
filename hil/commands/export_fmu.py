"""`hil export-fmu`: the project's cylinder as an FMI 2.0 co-simulation FMU (pythonfmu).

    hil export-fmu cylinder.fmu                          # the shipped parameter set
    hil export-fmu rig.fmu --params my_rig.toml --tick 0.001

The FMU runs `hil.plant.model.Cylinder` (`hil.plant.fmi.cylinder_slave`) in the importing
tool's Python, which must have this project installed (docs/fmi.md). `--params` sets the
start values of its parameters; `--tick` the model's fixed step, which is also the FMU's
DefaultExperiment stepSize.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.plant.fmi.export import CYLINDER_MAP, export_cylinder


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("export-fmu", help="export the hydraulic cylinder as an FMI 2.0 "
                                          "co-simulation FMU (pythonfmu)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("fmu", help="the .fmu file to write")
    p.add_argument("--params", help="HydraulicParams TOML (default: the shipped set)")
    p.add_argument("--tick", type=float, default=5e-4,
                   help="the model's fixed step and the FMU's stepSize (s, default 0.0005)")
    p.add_argument("--substeps", type=int, default=10,
                   help="integration steps per model step (default 10)")
    p.add_argument("--initial-position", type=float, default=0.05,
                   help="start position (m, default 0.05)")
    p.add_argument("--map", metavar="TOML",
                   help="also write the FMU map for `hil plant --driver fmu --fmu-map`")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = export_cylinder(args.fmu, params=args.params, tick_s=args.tick,
                          substeps=args.substeps, initial_position_m=args.initial_position)
    if args.map:
        Path(args.map).write_text(CYLINDER_MAP)
    print(json.dumps({"fmu": str(out), "map": args.map, "fmi_version": "2.0",
                      "step_s": args.tick}))
    return 0
