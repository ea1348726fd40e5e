"""Voxel vs pillar encoder: training-step and per-frame inference time of one model with
`model.encoder=pillars` and with `model.encoder=voxel`, side by side with the ratio.

    python -m benchmarks.encoder [--presets cpu nuscenes] [--methods futuredet] [--steps 3]
                                 [--nsweeps 10] [--device cpu]

Run from the repository root. The rows are `benchmarks.model.bench` (batch 2, the toy world
of ~34k points per sweep, the first step a warm-up, the two encoders' steps interleaved) with
everything but the encoder the preset's. "infer" is per frame: loading, network, decoding
and the table.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from benchmarks.model import bench_workspace, print_side_by_side
from futuredet.config import Encoder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "nuscenes"])
    ap.add_argument("--methods", nargs="+", default=["futuredet"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--nsweeps", type=int, default=10)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")
    variants = {e.value: [f"model.encoder={e.value}"] for e in Encoder}
    with tempfile.TemporaryDirectory() as tmp:
        ws = bench_workspace(Path(tmp), args.steps, args.nsweeps)
        print_side_by_side(args.methods, args.presets, ws, args.steps, args.nsweeps, device,
                           variants)


if __name__ == "__main__":
    main()
