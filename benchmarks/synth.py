"""Throughput of `fd synth` end to end (simulation, ray casting, point files, tables).

    python benchmarks/synth.py [--scenes 20] [--workers 2] [--keep DIR]

Prints sweeps/s, wall time and the disk size of the dataset (written to a temp folder and
deleted afterwards unless --keep is given).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from pipeline.synth import SynthConfig, synthesize


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _cpu() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--duration-s", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None)
    args = ap.parse_args()
    out = args.keep or Path(tempfile.mkdtemp(prefix="fd-synth-bench-"))
    config = SynthConfig(scenes=args.scenes, duration_s=args.duration_s)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    cpu0 = _cpu()
    s = synthesize(config, out, workers=args.workers, overwrite=True, progress=False)
    wall = time.perf_counter() - t0
    cpu = _cpu() - cpu0
    size = _du(out)
    print(f"cores available: {len(os.sched_getaffinity(0))}, workers: {args.workers}")
    print(f"scenes {s.scenes}, sweeps {s.sweeps}, keyframes {s.keyframes}, "
          f"annotations {s.annotations}, points/sweep {s.points / s.sweeps:.0f}")
    print(f"wall {wall:.1f} s → {s.sweeps / wall:.1f} sweeps/s end to end")
    # on a shared machine wall time includes other users' load; CPU time does not
    print(f"cpu {cpu:.1f} s (all processes) → {s.sweeps / cpu:.1f} sweeps per CPU-second, "
          f"{2 * s.sweeps / cpu:.1f} sweeps/s on 2 dedicated cores; 1-min load avg "
          f"{load0:.1f} before, {os.getloadavg()[0]:.1f} after")
    print(f"disk {size / 2**30:.2f} GiB ({size / s.sweeps / 2**10:.0f} KiB/sweep; "
          f"tables {_du(out / config.version) / 2**20:.1f} MiB)")
    if args.keep is None:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
