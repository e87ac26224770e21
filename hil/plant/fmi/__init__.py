"""Plant models from the FMI ecosystem (docs/fmi.md).

- `hil.plant.fmi.fmu_map`: the map TOML that ties an FMU's variables to the plant's signals;
- `hil.plant.fmi.plant`: `FmuPlant`, a co-simulation FMU (FMI 2.0 or 3.0, through FMPy) checked at
  load and stepped once per plant tick. plant_node's `fmu` driver and `hil sim --driver fmu`
  both run it, so the node and the offline loop step the same FMU the same way;
- `hil.plant.fmi.export`: `hil export-fmu`, the project's cylinder as an FMI 2.0 co-simulation FMU
  (pythonfmu; `hil.plant.fmi.cylinder_slave` is the class the FMU runs).

FMPy and pythonfmu are the optional extra ``fmi`` (``pip install hydraulic-hil[fmi]``); they
are imported only when an FMU is used, and their absence is a clear error then.
"""
