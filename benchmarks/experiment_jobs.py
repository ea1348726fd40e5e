"""Wall time of the tiny table2 grid (tests/data/table2_tiny.toml, `--max-steps 2`, the toy
world) with `fd experiment run --jobs N`, side by side in one run, as a ratio to the first N.

    python -m benchmarks.experiment_jobs [--jobs 1 2] [--threads 1] [--repeat 1]

Run from the repository root (the toy world is `tests.toyworld`). Each run is a fresh out
folder and a subprocess, timed from its start to its exit. `--threads T` sets
OMP_NUM_THREADS=T for every run (unset: `--jobs 1` uses torch's default, `--jobs N` divides
the cores); the metrics of runs at one thread count are compared (identical or not).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

from tests.toyworld import make_toy_workspace

ROOT = Path(__file__).resolve().parents[1]
TOML = ROOT / "tests" / "data" / "table2_tiny.toml"
TOY = {"frames": 4, "nsweeps": 2, "cars": 3, "pedestrians": 1, "extent_m": 8,
       "car_speed_max_mps": 2.0}  # tests/test_experiment.py's toy world


def run_grid(ws: Path, out: Path, jobs: int, threads: int | None) -> float:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("OMP_NUM_THREADS", None)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "fd.cli", "experiment", "run", str(TOML),
                           "--data", str(ws), "--out", str(out), "--max-steps", "2",
                           "--jobs", str(jobs)], capture_output=True, text=True, env=env,
                          check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"--jobs {jobs} failed: {proc.stderr[-1000:]}")
    return wall


def metrics(out: Path) -> list[tuple]:
    rows = pq.read_table(out / "eval" / "metrics.parquet").to_pylist()
    return sorted(tuple(str(v) for v in r.values()) for r in rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--repeat", type=int, default=1)
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ws = make_toy_workspace(Path(tmp) / "toy", **TOY)
        walls: dict[int, list[float]] = {n: [] for n in a.jobs}
        ref: dict[int, list[tuple]] = {}
        for r in range(a.repeat):
            for n in a.jobs:  # interleaved: a load change hits every N alike
                out = Path(tmp) / f"E-{n}-{r}"
                walls[n].append(run_grid(ws, out, n, a.threads))
                ref.setdefault(n, metrics(out))
        base = min(walls[a.jobs[0]])
        print(f"tiny table2 grid (15 stages, --max-steps 2), OMP_NUM_THREADS="
              f"{a.threads if a.threads is not None else 'unset'}, {os.cpu_count()} CPUs")
        for n in a.jobs:
            best = min(walls[n])
            same = ref[n] == ref[a.jobs[0]]
            print(f"  --jobs {n}: {best:6.1f} s (best of {len(walls[n])}: "
                  f"{', '.join(f'{w:.1f}' for w in walls[n])})  × {base / best:.2f} vs --jobs "
                  f"{a.jobs[0]}  metrics {'identical' if same else 'differ'}")


if __name__ == "__main__":
    main()
