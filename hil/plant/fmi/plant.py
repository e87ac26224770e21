"""`FmuPlant`: a co-simulation FMU as the plant, stepped once per plant tick.

Checked at load, so a node refuses to start instead of failing in its loop: the file is an
FMI 2.0 or 3.0 FMU with a co-simulation interface; every mapped variable exists, is a real
(FMI 2 Real, FMI 3 Float64) and has the right causality (valve: input, measurements: output,
[parameters]: parameter); and the step size fits the tick: it must divide the tick, and the
plant then takes tick/step sub-steps per tick.

Per tick the caller reads (`measure`, `reading`) and then `step(u)`s, as plant_node and
`hil sim` do. A `doStep` that fails (the FMU's status is discard, error or fatal, or the call
raises) never reaches the caller: the valve input goes to its safe value (command 0), the
failure is counted and logged (1st, 2nd, 4th, ... time), the outputs keep their last good
values with `fault` set, and the next tick tries again with the valve closed until a step
succeeds. The FMU's time only advances on success, as the standard requires of the
communication points.

The per-tick calls go straight to the FMI functions with arrays made once here: FMPy's
convenience wrappers build new ctypes arrays per call, which the 0.5 ms tick need not pay.
"""

from __future__ import annotations

import ctypes
import logging
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.core.errors import ConfigError
from hil.plant.fmi.fmu_map import FmuMap, Signal

log = logging.getLogger(__name__)

_REAL = {"Real", "Float64"}
_STEP_TOL = 1e-9  # relative: a step of 0.5 ms / n written with 16 digits still "divides"


@dataclass
class FmuInfo:
    """What the load found, for logs, recordings and `describe()`."""

    path: str
    fmi_version: str
    model_name: str
    generation_tool: str | None
    step_s: float
    substeps: int
    step_source: str


def _fmpy() -> Any:
    try:
        import fmpy
    except ImportError:
        raise ConfigError("the FMU plant needs FMPy: pip install 'hydraulic-hil[fmi]' "
                          "(or pip install fmpy)") from None
    return fmpy


class FmuPlant:
    """One instance of a co-simulation FMU behind the plant's signals.

    Parameters
    ----------
    fmu_path : the .fmu file.
    fmu_map : an `FmuMap` or the path of its TOML.
    tick_s : the plant tick (the session's plant.tick_s).
    instantiate : False only checks (model description, map, step size) and loads no code:
        what `hil lab` does before it starts any node.
    """

    def __init__(self, fmu_path: str | Path, fmu_map: FmuMap | str | Path, *,
                 tick_s: float, instance_name: str = "plant", instantiate: bool = True) -> None:
        fmpy = _fmpy()
        from fmpy.model_description import ModelDescription

        self.map = fmu_map if isinstance(fmu_map, FmuMap) else FmuMap.load(fmu_map)
        if not (tick_s > 0 and math.isfinite(tick_s)):
            raise ConfigError(f"tick_s must be a positive number of seconds, got {tick_s!r}")
        self.tick_s = float(tick_s)
        path = Path(fmu_path)
        if not path.is_file():
            raise ConfigError(f"FMU {path}: no such file")
        try:
            md: ModelDescription = fmpy.read_model_description(str(path), validate=True)
        except Exception as exc:  # FMPy raises plain Exceptions for a bad archive or XML
            raise ConfigError(f"FMU {path}: cannot read its model description: {exc}") from None
        self.model_description = md
        self._where = f"FMU {path.name}"
        version = md.fmiVersion or "?"
        if not (version.startswith("2.") or version.startswith("3.")):
            raise ConfigError(f"{self._where}: FMI {version} is not supported (FMI 2.0 and "
                              f"3.0 co-simulation are)")
        if md.coSimulation is None:
            kinds = [k for k, v in (("model exchange", md.modelExchange),
                                    ("scheduled execution",
                                     getattr(md, "scheduledExecution", None))) if v]
            raise ConfigError(f"{self._where}: not a co-simulation FMU (it offers "
                              f"{' and '.join(kinds) or 'no interface'}); export it with the "
                              f"co-simulation interface and a fixed-step solver (docs/fmi.md)")
        self.fmi3 = version.startswith("3.")
        variables = {v.name: v for v in md.modelVariables}
        self._vr_valve = self._check(variables, "valve", self.map.valve, "input")
        outputs = self.map.outputs()
        self._out_names = list(outputs)
        self._out_signals: list[Signal] = list(outputs.values())
        out_vrs = [self._check(variables, k, s, "output") for k, s in outputs.items()]
        params = {}
        for name, value in self.map.parameters.items():
            v = variables.get(name)
            if v is None:
                raise ConfigError(f"{self._where}: {self.map.source}: parameters.{name}: no "
                                  f"such variable{_near(name, variables)}")
            if v.causality != "parameter":
                raise ConfigError(f"{self._where}: {self.map.source}: parameters.{name} has "
                                  f"causality {v.causality!r}, not 'parameter'")
            params[name] = (v, value)
        step, substeps, source = self._step_size(md)
        platforms = fmpy.supported_platforms(str(path))
        if fmpy.platform not in platforms:
            raise ConfigError(
                f"{self._where}: no binary for this platform ({fmpy.platform}); it has "
                f"{', '.join(platforms) or 'none'}. Export it on (or for) this platform"
                + (", or compile its sources (fmpy compile)" if "c-code" in platforms else ""))
        self.info = FmuInfo(str(path), version, md.modelName, md.generationTool, step,
                            substeps, source)
        self.step_s, self.substeps = step, substeps
        self.fmu: Any = None
        self._unzipdir: str | None = None
        if not instantiate:
            return
        self._unzipdir = fmpy.extract(str(path))
        try:
            self._instantiate(md, instance_name, params, out_vrs)
        except ConfigError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise ConfigError(f"{self._where}: cannot instantiate and initialise it: {exc}") \
                from None
        self.time = 0.0
        self.step_failures = 0
        self.steps = 0
        self.fault = False
        self.last_error: str | None = None
        self._u_fmu = self._to_fmu(0.0)
        self._values = [0.0] * len(self._out_names)
        self._read_outputs()

    # -- load-time checks -----------------------------------------------------------------------
    def _check(self, variables: dict[str, Any], key: str, sig: Signal, causality: str) -> int:
        v = variables.get(sig.name)
        if v is None:
            raise ConfigError(f"{self._where}: {self.map.source}: {key} = {sig.name!r}: no such "
                              f"variable{_near(sig.name, variables)}")
        if v.causality != causality:
            raise ConfigError(f"{self._where}: {self.map.source}: {key} = {sig.name!r} has "
                              f"causality {v.causality!r}; the {key} must be an {causality}")
        if v.type not in _REAL:
            raise ConfigError(f"{self._where}: {self.map.source}: {key} = {sig.name!r} is of "
                              f"type {v.type}; it must be a real (Real / Float64)")
        if getattr(v, "dimensions", None):
            raise ConfigError(f"{self._where}: {key} = {sig.name!r} is an array; map a scalar")
        return int(v.valueReference)

    def _step_size(self, md: Any) -> tuple[float, int, str]:
        """(step, sub-steps per tick, where the step came from)."""
        tick = self.tick_s
        cs = md.coSimulation
        if self.map.step_s is not None:
            asked, source = self.map.step_s, f"step.size_s of {self.map.source}"
        elif self.fmi3 and getattr(cs, "fixedInternalStepSize", None):
            asked, source = float(cs.fixedInternalStepSize), "its fixedInternalStepSize"
        elif md.defaultExperiment is not None and md.defaultExperiment.stepSize:
            asked, source = float(md.defaultExperiment.stepSize), \
                "its DefaultExperiment stepSize"
        else:
            return tick, 1, "the plant tick (the FMU declares no step size)"
        if asked > tick * (1 + _STEP_TOL):
            raise ConfigError(
                f"{self._where}: {source} is {asked:g} s, longer than the plant tick "
                f"{tick:g} s: the plant must step every tick. Export it with a fixed step "
                f"that divides {tick:g} s (docs/fmi.md), or set [step] size_s in the map if "
                f"the FMU can take {tick:g} s steps")
        n = round(tick / asked)
        if abs(n * asked - tick) > _STEP_TOL * tick:
            raise ConfigError(
                f"{self._where}: {source} is {asked:g} s, which does not divide the plant tick "
                f"{tick:g} s ({tick / asked:.4g} steps per tick): export it with a step of "
                f"{tick:g} s / n (docs/fmi.md)")
        return tick / n, n, source

    def _instantiate(self, md: Any, name: str, params: dict[str, Any],
                     out_vrs: list[int]) -> None:
        if self.fmi3:
            from fmpy.fmi3 import FMU3Slave

            fmu: Any = FMU3Slave(guid=md.guid, unzipDirectory=self._unzipdir,
                                 modelIdentifier=md.coSimulation.modelIdentifier,
                                 instanceName=name)
            fmu.instantiate()
            self._set_params(fmu, params)
            fmu.enterInitializationMode(startTime=0.0)
            fmu.exitInitializationMode()
            vr_t = ctypes.c_uint32
        else:
            from fmpy.fmi2 import FMU2Slave

            fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzipdir,
                            modelIdentifier=md.coSimulation.modelIdentifier,
                            instanceName=name)
            if (md.generationTool or "").startswith("PythonFMU"):
                _pythonfmu_preimport(Path(self._unzipdir))
            fmu.instantiate()
            self._set_params(fmu, params)
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
            vr_t = ctypes.c_uint
        self.fmu = fmu
        n = len(out_vrs)
        self._c_out_vrs = (vr_t * n)(*out_vrs)
        self._c_out = (ctypes.c_double * n)()
        self._c_in_vr = (vr_t * 1)(self._vr_valve)
        self._c_in = (ctypes.c_double * 1)()
        self._n_out = n
        comp = fmu.component
        if self.fmi3:
            get, put = _held(fmu, "fmi3GetFloat64"), _held(fmu, "fmi3SetFloat64")
            self._get = lambda: get(comp, self._c_out_vrs, n, self._c_out, n)
            self._put = lambda: put(comp, self._c_in_vr, 1, self._c_in, 1)
            from fmpy.fmi3 import fmi3Boolean, fmi3Float64

            do3 = _held(fmu, "fmi3DoStep")
            flags = [fmi3Boolean(), fmi3Boolean(), fmi3Boolean()]  # event, terminate, early
            last = fmi3Float64()
            refs = [ctypes.byref(f) for f in flags]
            true, ref_last = fmi3Boolean(True), ctypes.byref(last)

            def do(t: float, h: float) -> None:
                do3(comp, t, h, true, *refs, ref_last)
                if flags[1].value:  # terminateSimulation: it cannot go on; a failed step
                    raise RuntimeError("fmi3DoStep: the FMU asks to terminate the simulation")

            self._do = do
        else:
            get, put, do2 = (_held(fmu, f) for f in ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep"))
            self._get = lambda: get(comp, self._c_out_vrs, n, self._c_out)
            self._put = lambda: put(comp, self._c_in_vr, 1, self._c_in)
            self._do = lambda t, h: do2(comp, t, h, 1)

    def _set_params(self, fmu: Any, params: dict[str, Any]) -> None:
        for name, (v, value) in params.items():
            vr = [v.valueReference]
            try:
                if v.type in _REAL:
                    (fmu.setFloat64 if self.fmi3 else fmu.setReal)(vr, [float(value)])
                elif v.type == "Boolean":
                    fmu.setBoolean(vr, [bool(value)])
                elif v.type in ("Integer", "Int32"):
                    if int(value) != value:
                        raise ConfigError(f"{self._where}: parameters.{name} is an integer "
                                          f"parameter, got {value!r}")
                    (fmu.setInt32 if self.fmi3 else fmu.setInteger)(vr, [int(value)])
                else:
                    raise ConfigError(f"{self._where}: parameters.{name} is of type {v.type}, "
                                      f"which a map cannot set")
            except ConfigError:
                raise
            except Exception as exc:
                raise ConfigError(f"{self._where}: setting parameters.{name} = {value!r} "
                                  f"failed: {exc}") from None

    # -- per tick -------------------------------------------------------------------------------
    def _to_fmu(self, u: float) -> float:
        s = self.map.valve
        return s.scale * u + s.offset

    def _read_outputs(self) -> None:
        self._get()
        c, sig = self._c_out, self._out_signals
        self._values = [sig[i].scale * c[i] + sig[i].offset for i in range(self._n_out)]

    def measure(self) -> float:
        """The position (m) at the start of this tick."""
        return self._values[0]

    def values(self) -> dict[str, float]:
        """Every mapped output by signal name (position, velocity, load_pressure, spool)."""
        return dict(zip(self._out_names, self._values, strict=True))

    def step(self, u: float) -> bool:
        """Advance one tick under valve command `u`; False (counted, logged) if it failed."""
        cmd = 0.0 if self.fault else u  # after a failure the valve stays closed until a
        #                                 step succeeds again
        self._c_in[0] = self._to_fmu(cmd)
        h, t = self.step_s, self.time
        try:
            self._put()
            for k in range(self.substeps):
                self._do(t + k * h, h)
            self._read_outputs()
        except Exception as exc:  # a status of discard, error or fatal (`_held`), or worse
            self._failed(exc)
            return False
        self.time = t + self.substeps * h
        self.steps += 1
        if self.fault:
            log.warning("%s: doStep succeeds again at t = %.4f s after %d failure(s)",
                        self._where, self.time, self.step_failures)
        self.fault = False
        return True

    def _failed(self, exc: Exception) -> None:
        self.step_failures += 1
        self.fault = True
        self.last_error = str(exc)
        try:  # the valve input to its safe value; the FMU may refuse it in its error state
            self._c_in[0] = self._to_fmu(0.0)
            self._put()
        except Exception:
            pass
        n = self.step_failures
        if n & (n - 1) == 0:
            log.error("%s: doStep at t = %.4f s failed (%s); valve closed, outputs held "
                      "(%d failure(s) so far)", self._where, self.time, exc, n)

    def safe_state(self) -> None:
        """The valve input to its safe value (command 0) without stepping."""
        self._c_in[0] = self._to_fmu(0.0)
        try:
            self._put()
        except Exception as exc:
            log.error("%s: could not close the valve input: %s", self._where, exc)

    def counters(self) -> dict[str, Any]:
        return {"fmu_steps": self.steps, "fmu_step_failures": self.step_failures,
                "fmu_time_s": self.time, "fmu_last_error": self.last_error}

    def describe(self) -> dict[str, Any]:
        i = self.info
        return {"fmu": i.path, "fmi_version": i.fmi_version, "model": i.model_name,
                "generation_tool": i.generation_tool, "step_s": i.step_s,
                "substeps": i.substeps, "step_source": i.step_source,
                "map": self.map.source}

    def close(self) -> None:
        fmu = getattr(self, "fmu", None)
        if fmu is not None:
            self.fmu = None
            try:
                fmu.terminate()
            except Exception:
                pass
            try:
                if (self.info.generation_tool or "").startswith("PythonFMU"):
                    # Neither free the instance nor unload the library: in a Python host,
                    # freeing a pythonfmu instance corrupts the heap (an abort later or at
                    # exit, in 2 of 8 runs of tests/test_fmi.py's heap test; none of 8 without
                    # it; NTNU-IHB/PythonFMU#228). Both go with the process.
                    pass
                else:
                    fmu.freeInstance()  # and unload the library
            except Exception as exc:
                log.warning("%s: freeInstance failed: %s", self._where, exc)
        unzipdir = getattr(self, "_unzipdir", None)
        if unzipdir:
            self._unzipdir = None
            shutil.rmtree(unzipdir, ignore_errors=True)


def _held(fmu: Any, name: str) -> Any:
    """FMU function `name`, called with the GIL held, raising on a status above warning.

    FMPy loads the library with ctypes.CDLL, which releases the GIL around every call: on the
    tick thread each of the tick's three calls then let any other thread of the plant's
    process take the interpreter, and the tick waited for it back (the driver's p50 was 64 µs
    in a lab against 10 µs alone). The same symbol through ctypes.PyDLL keeps the GIL: the
    tick owns the interpreter while it steps the model."""
    cdll_fn = fmu._functions[name]
    fn = getattr(ctypes.PyDLL(fmu.dll._name, handle=fmu.dll._handle), name)
    fn.argtypes, fn.restype = cdll_fn.argtypes, ctypes.c_int

    def call(*args: Any) -> int:
        status = fn(*args)
        if status > 1:  # fmi2Warning / fmi3Warning
            raise RuntimeError(f"{name} returned status {status}")
        return status

    return call


def _pythonfmu_preimport(unzipdir: Path) -> None:
    """Import a pythonfmu FMU's slave module here, before the FMU's library does.

    The library runs the module in this interpreter anyway (it finds it initialised), but it
    imports it from inside a foreign call. Native initialisation done there (the exported
    cylinder compiles or loads its numba kernel) corrupts the heap once the instance is freed
    ("corrupted double-linked list" at exit, reproduced under PYTHONMALLOC=debug with a single
    instance); done by this import it does not. The library then finds the module in
    `sys.modules`.
    """
    resources = unzipdir / "resources"
    try:
        name = (resources / "slavemodule.txt").read_text().strip()
    except OSError:
        return
    if name in sys.modules:
        return
    import importlib

    sys.path.insert(0, str(resources))
    try:
        importlib.import_module(name)
    except Exception as exc:  # the FMU's own instantiate will then report it properly
        log.warning("pythonfmu slave module %s did not import: %s", name, exc)
    finally:
        sys.path.remove(str(resources))


def _near(name: str, variables: dict[str, Any]) -> str:
    import difflib

    close = difflib.get_close_matches(name, list(variables), n=3)
    return f" (did you mean {', '.join(close)}?)" if close else ""
