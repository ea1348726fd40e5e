"""Where FutureDet's warped recurrence takes moving objects, step by step.

From the true step-0 centre of each moving val object, follow the most likely displacement
mode of every step (the path the splatted features take) and compare the position with the
truth and with the same model's step-0 velocity held constant. `--zero-residuals` removes
the learnt residuals, so the chain moves by the carried constant-velocity base alone.

    python scripts/research/chain_probe.py --run RUN --data WORKSPACE [--class-index 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames
from futuredet.infer import load_run
from pipeline.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--class-index", type=int, default=0, help="0 = car in the default config")
    ap.add_argument("--min-speed", type=float, default=3.0, help="m/s at step 0")
    ap.add_argument("--frames", type=int, default=25, help="every 8th val frame, this many")
    ap.add_argument("--zero-residuals", action="store_true")
    args = ap.parse_args()
    cfg, model = load_run(args.run, torch.device("cpu"))
    heads = model.heads
    if not heads.warp_modes:
        raise SystemExit("chain_probe: the run has no warped recurrence (model.warp_modes = 0)")
    if args.zero_residuals:
        with torch.no_grad():
            for conv in heads.flow:
                conv.weight.view(heads.warp_modes, 3, -1, 1, 1)[:, :2] = 0
                conv.bias.view(heads.warp_modes, 3)[:, :2] = 0
    frames = load_frames(Workspace(args.data), cfg, "val")[::8][:args.frames]
    ds = FrameDataset(frames, cfg, train=False)
    h, w = cfg.out_shape
    g, cell, dt = cfg.grid, cfg.out_cell_m, cfg.data.step_dt_s
    unit = cfg.target.vel_scale_mps * dt
    s_n = cfg.num_steps - 1
    err, along, cv = (np.zeros((0, s_n)) for _ in range(3))
    for i in range(len(ds)):
        with torch.no_grad():
            _, code, flow = model(collate([ds[i]])["points"], 1)
        frame = frames[i]
        for bx in frame.boxes[frame.labels == args.class_index]:
            if not np.isfinite(bx[:, 0]).all() or np.hypot(bx[0, 7], bx[0, 8]) < args.min_speed:
                continue
            p = bx[0, :2].copy()
            ix, iy = np.floor((p - (g.x_min_m, g.y_min_m)) / cell).astype(int)
            if not (0 <= ix < w and 0 <= iy < h):
                continue
            v = code[0, 0, args.class_index, 8:10, iy, ix].numpy() * cfg.target.vel_scale_mps
            e, a, c = [], [], []
            for s in range(s_n):
                ix, iy = np.floor((p - (g.x_min_m, g.y_min_m)) / cell).astype(int)
                if not (0 <= ix < w and 0 <= iy < h):
                    break
                f = flow[0, s, :, :, iy, ix].numpy()
                p = p + np.clip(f[np.argmax(f[:, 2]), :2], -heads.warp_max_code,
                                heads.warp_max_code) * unit
                true = bx[s + 1, :2] - bx[0, :2]
                e.append(np.hypot(*(p - bx[s + 1, :2])))
                a.append(np.dot(p - bx[0, :2], true) / max(np.dot(true, true), 1e-6))
                c.append(np.hypot(*(bx[0, :2] + v * dt * (s + 1) - bx[s + 1, :2])))
            if len(e) == s_n:
                err, along, cv = (np.vstack([m, [x]]) for m, x in ((err, e), (along, a), (cv, c)))
    print(f"{len(err)} moving objects (class {args.class_index}, ≥ {args.min_speed} m/s), "
          f"medians per step{' (residuals zeroed)' if args.zero_residuals else ''}:")
    for s in range(s_n):
        print(f"step {s + 1}: chain error {np.median(err[:, s]):.2f} m, along-track "
              f"{np.median(along[:, s]):.2f} of the true distance, constant velocity "
              f"{np.median(cv[:, s]):.2f} m")


if __name__ == "__main__":
    main()
