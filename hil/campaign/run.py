"""Running a campaign: its cells, their chunks, where they run, and what is kept.

- Cells: every combination of the axes' values (`grid`), or `cells` draws from the axes'
  distributions (`random`, seeded by the campaign's seed).
- Chunks: a cell's runs in groups of `chunk_runs`. Each run's seed derives from the campaign's
  seed, the cell and the chunk (`numpy.random.SeedSequence` with that spawn key), never from
  where or when it runs, and a run's result depends on its seed alone
  (`hil.sim.engine.simulate_seeded`): the results are the same to the bit on one process or on a
  Dask cluster of any size.
- Cache: each finished chunk is written to `OUT/chunks/` (keyed by the specification's digest),
  so an interrupted campaign resumes where it stopped.
- Where: ``local`` (the default) on every core of this machine: one chunk in this process
  (numba threads over its runs), several on a pool of one single-threaded worker process per
  core; or on a Dask cluster: ``local:N`` starts a LocalCluster of N single-threaded worker
  processes, ``tcp://HOST:8786`` uses an existing scheduler (`dask.distributed`, the optional
  extra ``hydraulic-hil[cluster]``).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.spec import Axis, CampaignSpec
from hil.core.errors import ConfigError

COLUMNS_METRICS = ("overshoot", "rise_time_s", "settling_time_2_s", "settling_time_5_s",
                   "steady_state_error_m", "iae", "u_peak", "u_rms", "unstable", "undamped",
                   "rtt_mean_s", "rtt_p99_s")


@dataclass(frozen=True)
class Cell:
    index: int
    values: dict[str, Any]


def cells(spec: CampaignSpec) -> list[Cell]:
    """The campaign's cells, in a fixed order."""
    if spec.sample == "grid":
        names = [a.name for a in spec.axes]
        combos = itertools.product(*(a.values for a in spec.axes)) if spec.axes else [()]
        return [Cell(i, dict(zip(names, c, strict=True))) for i, c in enumerate(combos)]
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=(0xCE11,)))
    out = []
    for i in range(spec.cells):
        values: dict[str, Any] = {}
        for a in spec.axes:
            if a.distribution is None:
                values[a.name] = a.values[int(rng.integers(len(a.values)))]
                continue
            kind, lo, hi = a.distribution
            if kind == "uniform":
                values[a.name] = float(rng.uniform(lo, hi))
            elif kind == "loguniform":
                values[a.name] = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
            else:
                values[a.name] = float(rng.normal(lo, hi))
        out.append(Cell(i, values))
    return out


def chunks(spec: CampaignSpec) -> list[tuple[int, int, int]]:
    """(cell, chunk, runs in it) for every chunk of the campaign."""
    n = len(cells(spec))
    out = []
    for c in range(n):
        for k in range(math.ceil(spec.runs / spec.chunk_runs)):
            out.append((c, k, min(spec.chunk_runs, spec.runs - k * spec.chunk_runs)))
    return out


def run_seeds(spec: CampaignSpec, cell: int, chunk: int, n: int) -> np.ndarray:
    """The seeds of a chunk's runs: from the campaign's seed, the cell and the chunk only."""
    ss = np.random.SeedSequence(spec.seed, spawn_key=(cell, chunk))
    return ss.generate_state(n, dtype=np.uint32).astype(np.int64)


# -- one chunk ---------------------------------------------------------------------------------

@functools.lru_cache(maxsize=32)
def _designed(ms: float) -> Any:
    """The paper's method at a maximum sensitivity (once per value per process)."""
    import tomllib

    from hil.design.run import run_design
    from hil.law.pid2dof import ControllerConfig

    result = run_design(ms=ms)
    return ControllerConfig.from_toml_dict(tomllib.loads(result.controller_config()),
                                           f"hil design --ms {ms}")


@functools.lru_cache(maxsize=8)
def _default_controller() -> Any:
    from hil.law.pid2dof import ControllerConfig

    return ControllerConfig.load(None)


def cell_setup(spec: CampaignSpec, cell: Cell) -> tuple[Any, Any, Any, Any, Any]:
    """(controller, sim settings, plant parameters, linear tf or None, design of the cell's
    gains) for one cell."""
    from hil.plant.linearize import linearize
    from hil.plant.params import HydraulicParams
    from hil.sim.engine import SimSettings

    by = {a.name: a for a in spec.axes}
    params = HydraulicParams.default()
    plant_changes = {}
    for name, value in cell.values.items():
        a = by[name]
        if a.kind == "plant":
            base = getattr(params, a.key)
            plant_changes[a.key] = base * value if a.scale else value
    if plant_changes:
        try:
            params = replace(params, **plant_changes)
            params.__post_init__()  # type: ignore[operator]
        except (TypeError, ConfigError) as exc:
            raise ConfigError(f"cell {cell.index} {cell.values}: {exc}") from None
    ctrl_values = {a.key: cell.values[a.name] for a in spec.axes if a.kind == "controller"}
    controller = _designed(float(ctrl_values.pop("ms"))) if "ms" in ctrl_values else \
        _default_controller()
    if ctrl_values:
        controller = controller.with_(**ctrl_values)
    delay = cell.values.get("delay", spec.delay)
    profile = cell.values.get("profile", spec.profile)
    settings = SimSettings(duration_s=spec.duration_s, tick_s=spec.tick_s,
                           substeps=spec.substeps, order=spec.order,
                           split=spec.split, plant=spec.plant,
                           **({"delay": delay} if delay else {}),
                           **({"profile": profile} if profile else {}))
    linear_tf = None
    if spec.plant == "linear":
        lin = linearize(params)
        k, wn, xi = lin.k, lin.wn, lin.zeta
        for a in spec.axes:
            if a.kind == "linear":
                f = float(cell.values[a.name])
                k, wn, xi = (k * f, wn, xi) if a.key == "k" else (k, wn * f, xi) \
                    if a.key == "omega_n" else (k, wn, xi * f)
        a0 = wn * wn
        linear_tf = ([k * a0], [1.0, 2.0 * xi * wn, a0, 0.0])
    return controller, settings, params, linear_tf, None


def run_chunk(spec_dict: dict[str, Any], cell_index: int, chunk_index: int,
              n: int, threads: int | None = None) -> dict[str, np.ndarray]:
    """One chunk's runs (what a worker executes): the metrics of each, and its seed."""
    from hil.campaign.spec import parse_spec_dict
    from hil.sim.engine import simulate_seeded

    if threads is not None:
        import numba

        numba.set_num_threads(threads)
    spec = parse_spec_dict(spec_dict)
    cell = cells(spec)[cell_index]
    controller, settings, params, linear_tf, _ = cell_setup(spec, cell)
    seeds = run_seeds(spec, cell_index, chunk_index, n)
    out = simulate_seeded(controller, settings, seeds, params=params, linear_tf=linear_tf)
    out["seed"] = seeds
    return out


# -- the whole campaign ------------------------------------------------------------------------

class ChunkCache:
    """Finished chunks under OUT/chunks/DIGEST/, one .npz each."""

    def __init__(self, out: Path, spec: CampaignSpec) -> None:
        self.dir = out / "chunks" / spec.digest[:16]
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "spec.json").write_text(json.dumps(spec.to_dict(), indent=1,
                                                       sort_keys=True))

    def path(self, cell: int, chunk: int) -> Path:
        return self.dir / f"cell{cell:06d}-chunk{chunk:05d}.npz"

    def get(self, cell: int, chunk: int) -> dict[str, np.ndarray] | None:
        p = self.path(cell, chunk)
        if not p.exists():
            return None
        try:
            with np.load(p) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError):  # a chunk cut short by a kill: run it again
            return None

    def put(self, cell: int, chunk: int, result: dict[str, np.ndarray]) -> None:
        tmp = self.path(cell, chunk).with_suffix(".tmp.npz")
        np.savez(tmp, **result)
        tmp.replace(self.path(cell, chunk))


def execute(spec: CampaignSpec, out: Path, *, scheduler: str = "local",
            progress: Callable[[int, int, int], None] | None = None) -> dict[tuple[int, int],
                                                                             dict]:
    """Run every chunk not in the cache; returns all chunks' results by (cell, chunk).

    `progress(chunks_done, chunks_total, runs_done)` is called as chunks finish."""
    from hil.campaign.spec import spec_dict as to_spec_dict

    cache = ChunkCache(out, spec)
    todo, results = [], {}
    for c, k, n in chunks(spec):
        got = cache.get(c, k)
        if got is None:
            todo.append((c, k, n))
        else:
            results[(c, k)] = got
    total = len(todo) + len(results)
    runs_done = sum(len(r["seed"]) for r in results.values())
    if progress:
        progress(len(results), total, runs_done)
    raw = to_spec_dict(spec)
    for (c, k), result in _run_all(raw, todo, scheduler):
        cache.put(c, k, result)
        results[(c, k)] = result
        runs_done += len(result["seed"])
        if progress:
            progress(len(results), total, runs_done)
    return results


def _run_all(raw: dict[str, Any], todo: list[tuple[int, int, int]],
             scheduler: str) -> Iterator[tuple[tuple[int, int], dict]]:
    if not todo:
        return
    if scheduler == "local":
        workers = os.cpu_count() or 1
        if len(todo) == 1 or workers == 1:
            for c, k, n in todo:
                yield (c, k), run_chunk(raw, c, k, n)
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures import as_completed as done

        # spawn: a fork would copy numba's and zenoh's threads into a child that cannot use
        # them; each worker runs single-threaded, the pool is the parallelism
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(run_chunk, raw, c, k, n, 1): (c, k) for c, k, n in todo}
            for fut in done(futures):
                yield futures[fut], fut.result()
        return
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ConfigError(f"--scheduler {scheduler} needs dask.distributed: pip install "
                          f"'hydraulic-hil[cluster]'") from None
    if scheduler.startswith("local:"):
        try:
            workers = int(scheduler.split(":", 1)[1])
        except ValueError:
            raise ConfigError(f"--scheduler {scheduler!r}: local:N takes a number of "
                              f"workers") from None
        if workers < 1:
            raise ConfigError(f"--scheduler {scheduler!r}: needs at least one worker")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    elif scheduler.startswith("tcp://"):
        cluster = None
        client = Client(scheduler)
    else:
        raise ConfigError(f"--scheduler {scheduler!r}: allowed are local, local:N and "
                          f"tcp://HOST:PORT")
    try:
        # One thread per worker process: the cluster's workers are the parallelism.
        futures = {client.submit(run_chunk, raw, c, k, n, 1, pure=False): (c, k)
                   for c, k, n in todo}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def results_table(spec: CampaignSpec, results: dict[tuple[int, int], dict]) -> dict[str, Any]:
    """One row per run, in (cell, chunk, run) order: the cell's axis values, the run's index
    and seed, and every metric (columns as numpy arrays)."""
    all_cells = cells(spec)
    cols: dict[str, list] = {"cell": [], "run": [], "seed": []}
    for a in spec.axes:
        cols[a.name] = []
    for m in COLUMNS_METRICS:
        cols[m] = []
    for (c, k) in sorted(results):
        r = results[(c, k)]
        n = len(r["seed"])
        cols["cell"].extend([c] * n)
        cols["run"].extend(range(k * spec.chunk_runs, k * spec.chunk_runs + n))
        cols["seed"].extend(r["seed"].tolist())
        for a in spec.axes:
            cols[a.name].extend([all_cells[c].values[a.name]] * n)
        for m in COLUMNS_METRICS:
            cols[m].extend(r[m].tolist())
    return {k: np.asarray(v) for k, v in cols.items()}


def write_results(table: dict[str, Any], path: Path) -> Path:
    """The results file: Parquet (pyarrow)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({k: pa.array(v) for k, v in table.items()}), path)
    return path


def axis_number(axis: Axis, value: Any) -> float | None:
    """The number an axis value stands for (a delay template's number, a factor), if any."""
    if axis.numeric:
        return float(axis.numeric[axis.values.index(value)])
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float):
        return float(value)
    return None


def timed(f: Callable[[], Any]) -> tuple[Any, float]:
    t0 = time.perf_counter()
    return f(), time.perf_counter() - t0
