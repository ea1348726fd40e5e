"""Coverage of `fd evaluate --bootstrap`'s 95 % intervals on M simulated worlds.

Each world is an `fd synth` world of the default configuration (motion mix, duration, LiDAR)
except its size: 5 scenes of which the last 4 are `val` (`val_fraction` 0.75), so its val
split has the default world's 4 val scenes; only the seed differs between worlds (seeds 1 … M).
A scene depends only on (seed, scene index), so these val scenes are drawn like the default
world's. On each: `fd prepare`, the simulated detector (seed = the world's seed), the
constant-position and constant-velocity baselines, then `fd evaluate` with B resamples for
each unit: scene, segment (`--segment-length` keyframes) and single keyframe (segment length
1). The point clouds are deleted after `fd prepare` (the baselines need none).

The "truth" of a metric is its mean over the M worlds' point estimates; an interval covers
when it contains it. Coverage = the fraction of worlds whose interval covers (the sampling
variation of the mean itself adds ≈ 1/M of the variance: negligible against the intervals'
own error at M = 30). Also printed: the standard deviation over worlds of each point
estimate and of the paired difference cv − cp, against the mean bootstrap standard errors, and
the val scenes needed to resolve a 1-point paired difference at 95 % (1.96 · sd · √(4 / n)
≤ 1 point).

    nice -n 10 python benchmarks/coverage.py --worlds ws/coverage --m 30 [--resamples 1000]

Worlds are built once and reused (a world folder with predictions is complete); the
evaluation of each world is rerun. Last line: JSON with the coverage table.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from baselines.constant import Baseline, write_baselines
from pipeline.prepare import prepare_workspace
from pipeline.simdet import SimDetConfig, write_simdet
from pipeline.synth import SynthConfig, synthesize

SCENES, VAL_FRACTION = 5, 0.75  # 4 val scenes, as the default world's 20 × 0.2
PREDICTIONS = "predictions/simdet-baselines.parquet"


def build_world(root: Path, seed: int, workers: int = 1) -> Path:
    """Workspace root/w<seed> with simdet + cp/cv predictions on its val split (reused)."""
    ws = root / f"w{seed:03d}"
    if (ws / PREDICTIONS).exists():
        return ws
    cfg = SynthConfig(scenes=SCENES, seed=seed, val_fraction=VAL_FRACTION)
    data = ws / "dataset"
    if not (data / cfg.version / "scene.json").exists():
        synthesize(cfg, data, workers=workers, overwrite=True, progress=False)
    if not (ws / "prepare.json").exists():
        prepare_workspace(data, cfg.version, ws, workers=workers, progress=False)
    shutil.rmtree(data / "samples", ignore_errors=True)  # point clouds: not needed any more
    shutil.rmtree(data / "sweeps", ignore_errors=True)
    det = ws / "detections" / "simdet.parquet"
    if not det.exists():
        write_simdet(ws, det, split="val", config=SimDetConfig(seed=seed))
    write_baselines(ws, "simdet", [Baseline.CP, Baseline.CV], ws / PREDICTIONS, split="val")
    return ws


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=Path, required=True, help="folder of the world workspaces")
    ap.add_argument("--m", type=int, default=30)
    ap.add_argument("--build-only", action="store_true")
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--segment-length", type=int, default=8)
    args = ap.parse_args()
    t0 = time.perf_counter()
    for seed in range(1, args.m + 1):
        t1 = time.perf_counter()
        build_world(args.worlds, seed)
        print(f"world {seed}/{args.m} ready in {time.perf_counter() - t1:.0f} s "
              f"(total {time.perf_counter() - t0:.0f} s)", flush=True)
    if args.build_only:
        return
    raise SystemExit("evaluation phase: see below")


if __name__ == "__main__":
    main()
