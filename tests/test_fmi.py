"""FMU plants (issue 18): the cylinder exported with `hil export-fmu` and loaded back through
the fmu driver, a foreign FMI 3.0 FMU compiled here from FMPy's C template, bad FMUs and
maps refused at load, failed steps survived, and a real `hil lab` session over TCP.

The round trip's bound. The exported FMU runs the built-in model's own code
(`hil.plant.model.Cylinder`, same integrator, same 10 substeps per 0.5 ms tick), and FMI
passes the valve command and the outputs as float64, so in exact terms the FMU reproduces the
built-in driver's trajectory with zero error; the only allowance is one LSB of the position
sensor (`sensor.resolution_m`, 1 µm), the granularity at which the two could differ at all.
That is far inside the model's own error, its discretisation error against the same scheme at
0.5 µs, which the test computes alongside (0.035 mm in README's table) and also asserts
against, as the issue words it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fmpy", reason="the fmi extra (pip install 'hydraulic-hil[fmi]')")
pytest.importorskip("pythonfmu", reason="the fmi extra (pip install 'hydraulic-hil[fmi]')")

from hil.core.errors import ConfigError  # noqa: E402
from hil.law.pid2dof import ControllerConfig  # noqa: E402
from hil.plant.fmi.export import CYLINDER_MAP, export_cylinder  # noqa: E402
from hil.plant.fmi.fmu_map import FmuMap  # noqa: E402
from hil.plant.fmi.plant import FmuPlant  # noqa: E402
from hil.plant.params import HydraulicParams  # noqa: E402
from hil.protocol.status import STATUS_DRIVER_FAULT  # noqa: E402
from hil.recording.read import read_tables  # noqa: E402
from hil.session.config import load_session  # noqa: E402
from hil.sim.engine import SimSettings, simulate  # noqa: E402

TICK = 5e-4
CLI = [sys.executable, "-m", "hil"]


@pytest.fixture(scope="module")
def cylinder(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The cylinder exported by the CLI, with the map it writes."""
    d = tmp_path_factory.mktemp("cylinder")
    fmu, fmu_map = d / "cylinder.fmu", d / "cylinder_map.toml"
    p = subprocess.run([*CLI, "export-fmu", str(fmu), "--map", str(fmu_map)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["fmu"] == str(fmu)
    return fmu, fmu_map


def _write_map(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# -- export: what the FMU declares ------------------------------------------------------------

def test_export_declares_named_documented_variables_and_the_params_as_start_values(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    import fmpy

    md = fmpy.read_model_description(str(cylinder[0]), validate=True)
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    assert float(md.defaultExperiment.stepSize) == TICK
    by = {v.name: v for v in md.modelVariables}
    assert by["u"].causality == "input"
    for name in ("position_m", "velocity_m_s", "load_pressure_pa", "spool"):
        assert by[name].causality == "output" and by[name].description
    params = HydraulicParams.default().to_toml_dict()
    for section, table in params.items():
        for key, value in table.items():
            v = by[f"{section}.{key}"]
            assert v.causality == "parameter" and float(v.start) == value and v.description
    # --params: another set's values become the start values
    mine = tmp_path / "rig.toml"
    text = (Path(__file__).parents[1] / "hil/data/hydraulic_default.toml").read_text()
    mine.write_text(text.replace("moving_mass_kg = 1.762", "moving_mass_kg = 3.5"))
    out = export_cylinder(tmp_path / "rig.fmu", params=mine)
    md2 = fmpy.read_model_description(str(out))
    assert float({v.name: v for v in md2.modelVariables}["cylinder.moving_mass_kg"].start) == 3.5
    with pytest.raises(ConfigError, match="moving_mass_kg must be > 0"):
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace("moving_mass_kg = 1.762", "moving_mass_kg = -1"))
        export_cylinder(tmp_path / "bad.fmu", params=bad)
    assert not (tmp_path / "bad.fmu").exists()
    with pytest.raises(ConfigError, match="must end in .fmu"):
        export_cylinder(tmp_path / "cylinder.zip")
    with pytest.raises(ConfigError, match="outside the stroke"):
        export_cylinder(tmp_path / "far.fmu", initial_position_m=0.5)


def test_loading_stepping_and_freeing_the_exported_fmu_leaves_a_sound_heap(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    """Two instances loaded, stepped and closed in one interpreter, which then exits cleanly
    under Python's debug allocator. It aborted ("corrupted double-linked list", exit code 134)
    before `hil.plant.fmi.plant` imported a pythonfmu FMU's slave module itself (the numba kernel
    was first loaded from inside the FMU library's call), and in 2 of 8 runs while `close` still
    freed a pythonfmu instance (it no longer does)."""
    fmu, fmu_map = cylinder
    code = (
        "import sys\n"
        "from hil.plant.fmi.plant import FmuPlant\n"
        "for _ in range(2):\n"
        f"    p = FmuPlant({str(fmu)!r}, {str(fmu_map)!r}, tick_s={TICK!r})\n"
        "    for _ in range(2000):\n"
        "        assert p.step(0.6)\n"
        "    p.close()\n"
        "print('position', p.values()['position'])\n")
    script = tmp_path / "load_step_free.py"  # a file: with -c the heap happened to survive
    script.write_text(code)
    env = {**os.environ, "PYTHONMALLOC": "debug"}
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=120, env=env)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    assert float(r.stdout.split()[-1]) > 0.06  # it moved: the valve was open


# -- (a) the round trip in hil sim ------------------------------------------------------------

def test_round_trip_hil_sim_with_the_exported_fmu_reproduces_the_builtin_driver(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    fmu, fmu_map = cylinder
    rec = tmp_path / "fmu_sim.mcap"
    p = subprocess.run([*CLI, "sim", "--driver", "fmu", "--fmu", str(fmu), "--fmu-map",
                        str(fmu_map), "--delay", "const:0.03", "--json", "--record", str(rec)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    metrics = json.loads(p.stdout)
    assert metrics["fmu"]["fmu_steps"] == 12000 and metrics["fmu"]["fmu_step_failures"] == 0
    x_fmu = read_tables(rec)["/plant/state"].columns["position_m"]

    controller = ControllerConfig.load(None)
    settings = SimSettings(delay="const:0.03")
    builtin = simulate(controller, settings)
    x_ref = builtin.position[0]
    assert x_ref.max() - x_ref.min() > 0.09  # the loop followed the 0.1 m pulse
    own_error = np.max(np.abs(x_ref - simulate(
        controller, SimSettings(delay="const:0.03", substeps=1000)).position[0]))
    err = np.max(np.abs(x_fmu - x_ref))
    resolution = HydraulicParams.default().sensor_resolution
    assert len(x_fmu) == len(x_ref)
    assert err <= resolution, f"FMU vs built-in {err:.3g} m > one sensor LSB"
    assert err < own_error, (err, own_error)
    # and the same metrics as the built-in driver's run
    for key in ("overshoot", "rise_time_s", "iae", "settling_time_5_s"):
        assert metrics[key] == pytest.approx(builtin.metrics()[key], abs=1e-9)


def test_sub_steps_five_fmu_steps_per_tick_give_the_same_trajectory(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    """A 0.1 ms model step of 2 substeps: the plant calls doStep 5 times per tick, and the
    FMU integrates the same 10 × 50 µs per tick as the built-in model, so the closed loop is
    the built-in one (a wrong sub-step count or time would change it)."""
    fine = export_cylinder(tmp_path / "fine.fmu", tick_s=1e-4, substeps=2)
    plant = FmuPlant(fine, cylinder[1], tick_s=TICK)
    settings = SimSettings(delay="const:0.03", duration_s=3.0)
    try:
        assert plant.substeps == 5
        x_fmu = simulate(ControllerConfig.load(None), settings, plant_model=plant).position[0]
        assert plant.counters()["fmu_step_failures"] == 0
        assert plant.time == pytest.approx(3.0)
    finally:
        plant.close()
    x_ref = simulate(ControllerConfig.load(None), settings).position[0]
    assert x_ref.max() > 0.12
    assert np.max(np.abs(x_fmu - x_ref)) <= HydraulicParams.default().sensor_resolution


# -- (b) a foreign FMU: FMI 3.0, C sources from FMPy's template, built with gcc ----------------

@pytest.fixture(scope="module")
def foreign_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """FMPy's own FMI 3.0 co-simulation template (fmpy.template: modelDescription.xml and
    sources/model.c, written by FMPy, not here), compiled with the machine's C compiler."""
    import fmpy
    from fmpy.template import create_fmu, generate_model_description
    from fmpy.util import create_zip_archive

    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (gcc or cc) on this machine to build the foreign FMU")
    d = tmp_path_factory.mktemp("foreign")
    src = d / "source.fmu"
    create_fmu(generate_model_description(n_parameters=1, n_inputs=1, n_outputs=2,
                                          n_states=0), src)
    unz = d / "unzipped"
    zipfile.ZipFile(src).extractall(unz)
    binaries = unz / "binaries" / "x86_64-linux"
    binaries.mkdir(parents=True)
    subprocess.run([cc, "-shared", "-fPIC", "-O2", f"-I{Path(fmpy.__file__).parent / 'c-code'}",
                    "-o", str(binaries / "model.so"), str(unz / "sources" / "model.c")],
                   check=True, capture_output=True, timeout=120)
    out = d / "model.fmu"
    create_zip_archive(out, unz)
    return out


def test_a_foreign_fmi3_fmu_loads_and_steps_with_substeps_parameters_and_scaling(
        tmp_path: Path, foreign_fmu: Path) -> None:
    base = 'valve = { name = "u0", scale = 2.0, offset = 0.1 }\n' \
           'position = { name = "y0", offset = 0.05 }\nvelocity = "y1"\n' \
           '[parameters]\np0 = 3.0\n'
    # Its DefaultExperiment asks for 1 ms steps: too long for the 0.5 ms tick, refused...
    with pytest.raises(ConfigError, match=r"DefaultExperiment stepSize is 0.001 s, longer "
                                          r"than the plant tick 0.0005 s"):
        FmuPlant(foreign_fmu, _write_map(tmp_path / "a.toml", base), tick_s=TICK)
    # ...unless the map says the step to take: 0.25 ms, two sub-steps per tick
    m = _write_map(tmp_path / "b.toml", base + "[step]\nsize_s = 0.00025\n")
    plant = FmuPlant(foreign_fmu, m, tick_s=TICK)
    try:
        info = plant.describe()
        assert info["fmi_version"] == "3.0" and info["generation_tool"].startswith("FMPy")
        assert (info["step_s"], info["substeps"]) == (0.00025, 2)
        for _ in range(40):
            assert plant.step(0.3)
        assert plant.time == pytest.approx(40 * TICK)
        assert plant.counters()["fmu_step_failures"] == 0
        fmu = plant.fmu
        assert fmu.getFloat64([1]) == [3.0]                      # the map's parameter
        assert fmu.getFloat64([2]) == [pytest.approx(2.0 * 0.3 + 0.1)]  # scaled valve input
        # the template has no equations: its outputs stay 0, seen through the map's offset
        assert plant.values() == {"position": 0.05, "velocity": 0.0}
        plant.safe_state()
        assert fmu.getFloat64([2]) == [pytest.approx(0.1)]       # command 0 -> the offset
    finally:
        plant.close()


# -- (c) bad FMUs and maps: refused at load, with the reason ------------------------------------

def _model_exchange_only(src: Path, dest: Path) -> Path:
    """`src` with its model description declaring model exchange instead of co-simulation."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = re.sub(rb"<CoSimulation\b[^>]*?(modelIdentifier=\"[^\"]*\")[^>]*?/?>",
                              rb"<ModelExchange \1/>", data)
                assert b"<ModelExchange" in data and b"<CoSimulation" not in data
            zout.writestr(item, data)
    return dest


@pytest.mark.parametrize(("map_text", "message"), [
    ('valve = "valve_cmd"\nposition = "position_m"\n',
     r"valve = 'valve_cmd': no such variable"),
    ('valve = "u"\nposition = "positon_m"\n',
     r"no such variable \(did you mean position_m"),
    ('valve = "position_m"\nposition = "position_m"\n',
     r"valve = 'position_m' has causality 'output'; the valve must be an input"),
    ('valve = "u"\nposition = "u"\n',
     r"position = 'u' has causality 'input'; the position must be an output"),
    ('valve = "u"\nposition = "cylinder.stroke_m"\n',
     r"has causality 'parameter'; the position must be an output"),
    ('valve = "u"\nposition = "position_m"\n[parameters]\nspool = 1.0\n',
     r"parameters.spool has causality 'output', not 'parameter'"),
    ('valve = "u"\nposition = "position_m"\n[step]\nsize_s = 0.0003\n',
     r"step.size_s of .* is 0.0003 s, which does not divide the plant tick 0.0005 s"),
    ('valve = "u"\nposition = "position_m"\n[step]\nsize_s = 0.001\n',
     r"is 0.001 s, longer than the plant tick"),
    ('position = "position_m"\n', r"missing 'valve'"),
    ('valve = "u"\n', r"missing 'position'"),
    ('valve = "u"\nposition = "position_m"\npressure = "load_pressure_pa"\n',
     r"unknown key\(s\) pressure"),
    ('valve = "u"\nposition = { name = "position_m", scale = 0 }\n',
     r"position.scale must not be 0"),
    ('valve = "u"\nposition = { name = "position_m", gain = 2 }\n',
     r"position: unknown key\(s\) gain"),
])
def test_a_bad_map_is_refused_at_load_with_the_reason(tmp_path: Path,
                                                     cylinder: tuple[Path, Path],
                                                     map_text: str, message: str) -> None:
    m = _write_map(tmp_path / "map.toml", map_text)
    with pytest.raises(ConfigError, match=message):
        FmuPlant(cylinder[0], m, tick_s=TICK, instantiate=False)


def test_a_bad_fmu_is_refused_at_load_with_the_reason(tmp_path: Path,
                                                     cylinder: tuple[Path, Path]) -> None:
    fmu, fmu_map = cylinder
    me = _model_exchange_only(fmu, tmp_path / "me.fmu")
    with pytest.raises(ConfigError, match=r"not a co-simulation FMU \(it offers model "
                                          r"exchange\)"):
        FmuPlant(me, fmu_map, tick_s=TICK, instantiate=False)
    slow = export_cylinder(tmp_path / "slow.fmu", tick_s=1e-3)  # a 1 ms model step
    with pytest.raises(ConfigError, match=r"DefaultExperiment stepSize is 0.001 s, longer than "
                                          r"the plant tick 0.0005 s"):
        FmuPlant(slow, fmu_map, tick_s=TICK, instantiate=False)
    odd = export_cylinder(tmp_path / "odd.fmu", tick_s=3e-4)
    with pytest.raises(ConfigError, match=r"0.0003 s, which does not divide"):
        FmuPlant(odd, fmu_map, tick_s=TICK, instantiate=False)
    # a 0.1 ms model step divides the tick: five sub-steps, accepted
    fine = FmuPlant(export_cylinder(tmp_path / "fine.fmu", tick_s=1e-4), fmu_map,
                    tick_s=TICK, instantiate=False)
    assert (fine.step_s, fine.substeps) == (pytest.approx(1e-4), 5)
    # an FMU without a binary for this platform (only its win64 one left in the archive)
    import fmpy

    assert fmpy.platform == "linux64", "this check strips the linux64 binary"
    win = tmp_path / "win64.fmu"
    with zipfile.ZipFile(fmu) as zin, zipfile.ZipFile(win, "w") as zout:
        for item in zin.infolist():
            if not item.filename.startswith("binaries/linux64"):
                zout.writestr(item, zin.read(item.filename))
    with pytest.raises(ConfigError, match=r"no binary for this platform \(linux64\); it has "
                                          r"win64"):
        FmuPlant(win, fmu_map, tick_s=TICK, instantiate=False)
    not_zip = tmp_path / "junk.fmu"
    not_zip.write_text("not an FMU")
    with pytest.raises(ConfigError, match="cannot read its model description"):
        FmuPlant(not_zip, fmu_map, tick_s=TICK)
    with pytest.raises(ConfigError, match="no such file"):
        FmuPlant(tmp_path / "missing.fmu", fmu_map, tick_s=TICK)
    with pytest.raises(ConfigError, match="cannot read FMU map"):
        FmuMap.load(tmp_path / "missing.toml")


def test_a_bad_fmu_stops_a_plant_node_and_a_lab_before_they_start(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    fmu, fmu_map = cylinder
    wrong = _write_map(tmp_path / "wrong.toml", 'valve = "u"\nposition = "u"\n')
    p = subprocess.run([sys.executable, "-m", "plant_node", "--driver", "fmu", "--fmu",
                        str(fmu), "--fmu-map", str(wrong), "--duration", "1"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "the position must be an output" in p.stderr
    assert "Traceback" not in p.stderr
    out = tmp_path / "lab"
    p = subprocess.run([*CLI, "lab", "--no-live", "--out", str(out), "--driver", "fmu",
                        "--fmu", str(fmu)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--fmu-map" in p.stderr, p.stderr
    assert not out.exists()


def test_a_failed_dostep_closes_the_valve_is_counted_and_the_node_keeps_its_schedule(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    """The map forces 0.25 ms steps on a model whose fixed step is 0.5 ms: every doStep is
    refused by the FMU (fmi2Error). The plant node, on a fake clock against a real controller
    node, runs every tick, publishes the held position with the driver-fault bit, and never
    lets the controller's command reach the FMU's valve."""
    from controller_node.node import ControllerNode
    from hil.core.clock import FakeClock
    from hil.link import open_link
    from plant_node.driver import load_driver
    from plant_node.node import PlantNode

    fmu, _ = cylinder
    forced = _write_map(tmp_path / "forced.toml", CYLINDER_MAP + "[step]\nsize_s = 0.00025\n")
    session = load_session(None, env={}, overrides={
        "link.transport": "loopback", "plant.driver": "fmu", "plant.fmu": str(fmu),
        "plant.fmu_map": str(forced)})
    driver = load_driver("fmu")(session)
    clock = FakeClock()
    p_link = open_link("loopback", "plant", listen="fmu-fail")
    c_link = open_link("loopback", "controller", connect="fmu-fail")
    plant = PlantNode(session, p_link, driver, clock)
    ctrl = ControllerNode(session, c_link, ControllerConfig.load(None), clock)
    try:
        ticks = 2000  # 1 s: the reference pulse starts at 0.5 s, the controller opens the valve
        for i in range(ticks):
            plant.tick()
            if i % 20 == 0:
                ctrl.receive(ctrl.link.recv_latest())
                ctrl.step()
        counters = driver.counters()
        assert counters["fmu_step_failures"] == ticks and counters["fmu_steps"] == 0
        assert "fmi2DoStep" in counters["fmu_last_error"]
        assert plant.stats.ticks == ticks and plant.stats.overruns == 0
        assert plant.stats.invalid_readings == 0
        assert ctrl.stats.commands > 0 and plant.valve > 0.3  # the controller asks to open
        vr_u = next(v.valueReference for v in driver.plant.model_description.modelVariables
                    if v.name == "u")
        assert driver.plant.fmu.getReal([vr_u]) == [0.0]  # the valve input: closed
        reading = driver.read(0, 0)
        assert reading.status & STATUS_DRIVER_FAULT and reading.position_m == pytest.approx(0.05)
        assert ctrl.sample.status & STATUS_DRIVER_FAULT  # it travelled in the STATE frame
    finally:
        plant.driver.close()


# -- (d) a real hil lab session with the FMU plant, and its recording replayed -----------------

@pytest.mark.slow
def test_a_lab_session_runs_the_fmu_plant_and_its_recording_replays(
        tmp_path: Path, cylinder: tuple[Path, Path]) -> None:
    """Three real processes over TCP, the plant stepping the exported FMU. Its recording
    replays with `hil replay` like any other, and re-running the built-in model on the valve
    commands the plant recorded gives the positions it recorded, tick by tick, to one sensor
    LSB: in the real node the FMU is the built-in cylinder."""
    from hil.plant.model import Cylinder

    fmu, fmu_map = cylinder
    out = tmp_path / "lab"
    p = subprocess.run([*CLI, "lab", "--transport", "tcp", "--duration", "4", "--no-live",
                        "--out", str(out), "--seed", "3", "--driver", "fmu", "--fmu", str(fmu),
                        "--fmu-map", str(fmu_map), "--profile",
                        "step:amplitude=0.08,offset=0.05,start=0.5"],
                       capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "driver fmu" in (out / "plant.log").read_text()
    from hil.recording import read_metadata

    driver = read_metadata(out / "plant.mcap")["driver"]
    assert driver["fmi_version"] == "2.0" and driver["fmu"] == str(fmu)
    r = subprocess.run([*CLI, "replay", str(out / "plant.mcap"), str(out / "controller.mcap"),
                        "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["rtt"]["n"] > 100 and report["tracking"]["overshoot"] is not None

    state = read_tables(out / "plant.mcap")["/plant/state"]
    seq = state.columns["seq"]
    assert seq[0] == 1 and np.all(np.diff(seq) == 1)  # every tick recorded
    x, u = state.columns["position_m"], state.columns["valve_applied"]
    assert np.all(state.columns["status"] & STATUS_DRIVER_FAULT == 0)
    assert x.max() > 0.12  # it followed the step up
    model = Cylinder(HydraulicParams.default(), tick_s=TICK)
    replayed = np.empty(len(x))
    for i in range(len(x)):
        replayed[i] = model.measure()
        model.step(float(u[i]))
    assert np.max(np.abs(replayed - x)) <= HydraulicParams.default().sensor_resolution


def test_the_map_in_docs_fmi_md_is_a_valid_map() -> None:
    import tomllib

    text = (Path(__file__).parents[1] / "docs/fmi.md").read_text()
    block = re.search(r"```toml\n(valve = .*?)```", text, re.S)
    assert block is not None
    m = FmuMap.from_dict(tomllib.loads(block.group(1)), "docs/fmi.md")
    assert m.load_pressure is not None and m.load_pressure.scale == 1e5
    assert m.parameters == {"cylinder.moving_mass_kg": 2.0} and m.step_s == 5e-4
