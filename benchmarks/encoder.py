"""Voxel vs pillar encoder: training-step and per-frame inference time of one model with
`model.encoder=pillars` and with `model.encoder=voxel`, side by side with the ratio.

    python -m benchmarks.encoder [--presets cpu nuscenes] [--methods futuredet] [--steps 3]
                                 [--nsweeps 10] [--device cpu]

Run from the repository root. Each row is `benchmarks.model.bench` (batch 1, the toy world of
~34k points per sweep, the first iteration a warm-up) for both encoders; everything but the
encoder is the preset's. "infer" is per frame: loading, network, decoding and the table.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from benchmarks.model import bench, bench_parser, bench_workspace
from futuredet.config import Encoder, Method, Preset


def main() -> None:
    args = bench_parser(__doc__, ["futuredet"]).parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")
    with tempfile.TemporaryDirectory() as tmp:
        ws = bench_workspace(Path(tmp), args.steps, args.nsweeps)
        print(f"{'method':10} {'preset':9} {'grid':8} {'prec':5} {'step ms pillars':>16} "
              f"{'voxel':>8} {'ratio':>6} {'infer ms pillars':>17} {'voxel':>8} {'ratio':>6}")
        for m in args.methods:
            for p in args.presets:
                r = {e: bench(Method(m), Preset(p), ws, args.steps, args.nsweeps, device,
                              (f"model.encoder={e.value}",)) for e in Encoder}
                a, b = r[Encoder.PILLARS], r[Encoder.VOXEL]
                print(f"{m:10} {p:9} {a['grid']:8} {a['precision']:5} "
                      f"{a['train_step_ms']:16.1f} {b['train_step_ms']:8.1f} "
                      f"{b['train_step_ms'] / a['train_step_ms']:6.2f} {a['infer_ms']:17.1f} "
                      f"{b['infer_ms']:8.1f} {b['infer_ms'] / a['infer_ms']:6.2f}")


if __name__ == "__main__":
    main()
