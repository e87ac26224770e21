"""Campaign throughput: the compiled kernel against the vectorised numpy path (issue 12).

1. 10,000 runs x 10 s of the nonlinear loop at 2 kHz (the paper's controller and gamma round
   trip, order-keeping channel: `hil sim`'s defaults) as a campaign on this machine's cores,
   from the first chunk to the results file; beside it in the same run, today's vectorised
   numpy path (`hil.sim.engine.simulate`, what `hil sim --runs N` ran) on `--numpy-runs` runs of the
   same length, compared per run (target: <= 60 s for the 10,000, ratio >= 5).
2. The same campaign of `--dask-runs` runs on a Dask LocalCluster of 1 and of 2 workers:
   speed-up (target >= 1.7) and whether the two results files are the same to the bit.
3. The CLI's start-up: `hil campaign` on a one-run campaign, process start to exit, and the
   part of it that is the run.

    python bench/bench_campaign.py [--runs 10000] [--numpy-runs 1000] [--dask-runs 6000]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.campaign.run import execute, results_table, write_results  # noqa: E402
from hil.campaign.spec import parse_spec  # noqa: E402


def spec(runs: int, chunk: int) -> dict:
    return {"campaign": {"name": "bench", "runs": runs, "seed": 1, "duration_s": 10.0,
                         "chunk_runs": chunk}, "axes": {}}


def timed_campaign(runs: int, chunk: int, out: Path, scheduler: str) -> tuple[float, Path]:
    s = parse_spec(spec(runs, chunk))
    t0 = time.perf_counter()
    table = results_table(s, execute(s, out, scheduler=scheduler))
    path = write_results(table, out / "results.parquet")
    return time.perf_counter() - t0, path


def numpy_path(runs: int) -> float:
    from hil.law.pid2dof import ControllerConfig
    from hil.sim.engine import SimSettings, simulate

    t0 = time.perf_counter()
    simulate(ControllerConfig.load(None), SimSettings(runs=runs, duration_s=10.0, seed=1))
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--numpy-runs", type=int, default=1000)
    # Each timing includes the cluster's start and close and each worker's first kernel load
    # (about 6-8 s here): 2,000 runs are too few to amortise them (1.2-1.6x measured).
    ap.add_argument("--dask-runs", type=int, default=6000)
    args = ap.parse_args()
    print(f"{os.cpu_count()} CPUs; load average {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp_p = Path(tmp)
        # warm the kernel's cache (the first compilation is a one-off per machine)
        timed_campaign(4, 4, tmp_p / "warm", "local")
        elapsed, _ = timed_campaign(args.runs, 625, tmp_p / "big", "local")
        per_fast = elapsed / args.runs
        t_np = numpy_path(args.numpy_runs)
        per_np = t_np / args.numpy_runs
        print(f"compiled: {args.runs} runs x 10 s in {elapsed:.1f} s ({per_fast * 1e3:.2f} ms "
              f"a run, {args.runs / elapsed:,.0f} runs/s; target <= 60 s)")
        print(f"numpy path (vectorised, `hil.sim.engine.simulate`): {args.numpy_runs} runs x "
              f"10 s in {t_np:.1f} s ({per_np * 1e3:.2f} ms a run); ratio {per_np / per_fast:.1f}x "
              f"(target >= 5)")
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            print("dask.distributed is not installed: the cluster comparison is left out")
        else:
            t1, f1 = timed_campaign(args.dask_runs, 100, tmp_p / "dask1", "local:1")
            t2, f2 = timed_campaign(args.dask_runs, 100, tmp_p / "dask2", "local:2")
            same = hashlib.sha256(f1.read_bytes()).digest() == \
                hashlib.sha256(f2.read_bytes()).digest()
            print(f"dask LocalCluster, {args.dask_runs} runs: 1 worker {t1:.1f} s, 2 workers "
                  f"{t2:.1f} s: speed-up {t1 / t2:.2f}x (target >= 1.7); results files "
                  f"{'identical' if same else 'DIFFERENT'}")
        tiny = tmp_p / "tiny.toml"
        tiny.write_text('[campaign]\nname = "tiny"\nruns = 1\nduration_s = 0.5\n')
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "hil", "campaign", str(tiny), "--out",
                              str(tmp_p / "tiny"), "--json"], capture_output=True, text=True,
                             check=True)
        wall = time.perf_counter() - t0
        doc = json.loads(run.stdout)
        print(f"CLI: `hil campaign` on one 0.5 s run: {wall:.2f} s from process start to exit, "
              f"of which {doc['elapsed_s'] - doc['start_up_s']:.2f} s running and writing "
              f"(imports, reading the spec and loading the compiled kernel: the rest)")
    print(f"load average at the end {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
