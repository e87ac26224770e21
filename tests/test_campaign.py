"""`hil campaign`: the spec's checks, results independent of where they ran, resuming."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.campaign.run import ChunkCache, cells, chunks, execute, results_table, run_seeds
from hil.campaign.spec import parse_spec
from hil.core.errors import ConfigError

SMALL = {
    "campaign": {"name": "small", "runs": 3, "seed": 7, "duration_s": 4.0, "chunk_runs": 2,
                 "delay": "gamma:mean=0.04,min=0.01"},
    "axes": {"plant.flow_coefficient": {"values": [0.6, 1.2], "scale": True},
             "delay": ["gamma:mean=0.03,min=0.01", "const:0.05"]},
}


@pytest.mark.parametrize(("data", "match"), [
    ({"campaign": {"runs": 2}}, r"campaign.duration_s is required"),
    ({"campaign": {"runs": 2, "duration_s": 1, "speed": 3}}, r"campaign.speed is unknown; "
                                                             r"allowed: name, runs"),
    ({"campaign": {"runs": 2, "duration_s": 1, "order": "lifo"}}, r"order must be one of "
                                                                 r"fifo, independent"),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"plant.mass_kg": [1, 2]}},
     r"unknown plant parameter 'mass_kg'; known: supply_pressure, .*mass"),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"delay": ["gamma:shap=2"]}},
     r"axes.delay: 'gamma:shap=2': .*unknown parameter\(s\) shap \(allowed: shape"),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"linear.k": [0.5, 1]}},
     r"linear.\* axes need campaign.plant = \"linear\""),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"controller.b": {"uniform": [0, 1]}}},
     r"a distribution \(uniform\) needs sample = \"random\""),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"controller.ms": [1.2],
                                                        "controller.kp": [10.0]}},
     r"give controller.ms .* or explicit controller.kp, not both"),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"controller.gain": [1.0]}},
     r"unknown controller setting 'gain'; known: ms, kp"),
    ({"campaign": {"runs": 2, "duration_s": 1}, "axes": {"delay": {"template": "const",
                                                                   "from": 0, "to": 1,
                                                                   "n": 2}}},
     r"must be a spec with \{\} for the number"),
])
def test_a_bad_spec_is_a_clear_error_naming_the_key_and_the_allowed_values(data, match) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_spec(data)


def test_seeds_derive_from_the_cell_and_the_chunk_only() -> None:
    spec = parse_spec(SMALL)
    assert len(cells(spec)) == 4
    assert chunks(spec) == [(c, k, n) for c in range(4) for k, n in ((0, 2), (1, 1))]
    a = run_seeds(spec, 1, 0, 2)
    assert (a == run_seeds(spec, 1, 0, 2)).all()
    assert not np.intersect1d(a, run_seeds(spec, 1, 1, 1)).size
    assert not np.intersect1d(a, run_seeds(spec, 2, 0, 2)).size


@pytest.mark.slow
def test_results_are_the_same_to_the_bit_on_one_process_a_pool_and_a_dask_cluster(
        tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed")
    spec = parse_spec(SMALL)
    tables = {}
    for name, scheduler in (("local", "local"), ("dask", "local:2")):
        results = execute(spec, tmp_path / name, scheduler=scheduler)
        tables[name] = results_table(spec, results)
    one = {k: v for k, v in tables["local"].items()}
    for key, column in tables["dask"].items():
        assert np.array_equal(column, one[key], equal_nan=column.dtype.kind == "f"), key
    assert len(one["run"]) == 4 * 3
    # a gamma delay: the runs of a cell differ from one another, so the seeds did their job
    cell0 = one["iae"][one["cell"] == 0]
    assert len(set(cell0.tolist())) == 3


@pytest.mark.slow
def test_an_interrupted_campaign_resumes_where_it_stopped(tmp_path: Path) -> None:
    spec = parse_spec(SMALL)
    first = results_table(spec, execute(spec, tmp_path, scheduler="local"))
    cache = ChunkCache(tmp_path, spec)
    gone = cache.path(2, 1)
    gone.unlink()
    cache.path(3, 0).write_bytes(b"cut short by a kill")  # a chunk whose write was killed
    done = []
    again = execute(spec, tmp_path, scheduler="local",
                    progress=lambda d, t, r: done.append((d, t)))
    assert done[0] == (len(chunks(spec)) - 2, len(chunks(spec)))  # two chunks to run again
    second = results_table(spec, again)
    for key in first:
        assert np.array_equal(first[key], second[key], equal_nan=first[key].dtype.kind == "f")


@pytest.mark.slow
def test_the_command_writes_results_summary_and_the_boundary_with_the_theory(
        tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    spec = tmp_path / "c.toml"
    spec.write_text('''
[campaign]
name = "boundary"
runs = 1
seed = 1
duration_s = 6.0
chunk_runs = 1

[axes]
"plant.flow_coefficient" = {values = [0.8, 1.4], scale = true}
delay = {template = "const:{}", values = [0.05, 0.28]}
''')
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "hil", "campaign", str(spec), "--out",
                          str(out), "--json"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    doc = json.loads(run.stdout)
    table = pq.read_table(out / "results.parquet").to_pydict()
    assert len(table["run"]) == 4 and {"iae", "unstable", "undamped", "delay"} <= set(table)
    assert (out / "boundary.png").stat().st_size > 10_000
    by_delay = {r["delay"]: r for r in doc["per_cell"] if r["plant.flow_coefficient"] == 1.4}
    # far inside the delay margin the loop settles; far beyond it, it diverges
    assert by_delay["const:0.05"]["undamped_fraction"] == 0.0
    assert by_delay["const:0.28"]["undamped_fraction"] == 1.0
    theory = doc["theory"]
    assert theory["wu"]["holds"] is False and theory["exact"]["delay_margin_nominal_s"] > 0.2
    assert doc["boundary"][1]["first_undamped_delay_s"] == 0.28


def test_a_bad_spec_fails_before_anything_runs(tmp_path: Path) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text('[campaign]\nruns = 2\nduration_s = 1\n[axes]\n"plant.nope" = [1, 2]\n')
    run = subprocess.run([sys.executable, "-m", "hil", "campaign", str(spec), "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert "unknown plant parameter 'nope'" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "out").exists()
