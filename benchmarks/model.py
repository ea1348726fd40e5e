"""Training-step and inference latency of the learned models, and the data-loading share.

    python benchmarks/model.py [--presets cpu nuscenes] [--methods detector futuredet]
                               [--steps 3] [--nsweeps 10] [--device cpu]

Frames come from a toy workspace with ~34k points per sweep (nuScenes-like density), so the
numbers include reading `nsweeps` point files and building targets. "table/assoc" is the
share of inference spent turning decoded peaks into the output table (FutureDet: backcast
association; detector: detections rows).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from futuredet.config import Method, Preset, apply_overrides, make_config
from futuredet.data import FrameDataset, collate, load_frames
from futuredet.infer import (
    autocast_dtype,
    detections_table,
    predict,
    predictions_table,
    prepare_model,
)
from futuredet.model import build_model, detection_loss
from futuredet.toyworld import make_toy_workspace
from pipeline.workspace import Workspace


def bench(method: Method, preset: Preset, ws: Path, steps: int, nsweeps: int,
          device: torch.device) -> dict:
    cfg = apply_overrides(make_config(method, preset), [f"nsweeps={nsweeps}", "batch_size=1"])
    frames = load_frames(Workspace(ws), cfg, "train")
    ds = FrameDataset(frames, cfg, train=True)
    torch.manual_seed(0)
    model = prepare_model(build_model(cfg), device)
    opt = torch.optim.AdamW(model.parameters(), 1e-4)
    dtype = autocast_dtype(cfg, device)
    t_data = t_step = 0.0
    for i in range(steps + 1):
        t0 = time.perf_counter()
        batch = collate([ds[i % len(ds)]])
        t1 = time.perf_counter()
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            hm, code = model(batch["points"], 1)
        loss, _ = detection_loss(hm, code, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        if i:  # first iteration is warm-up
            t_data += t1 - t0
            t_step += t2 - t1
    _, tm = predict(model, frames[:1], cfg, batch_size=1, device=device)  # warm-up
    n = min(len(frames), steps)
    res, tm = predict(model, frames[:n], cfg, batch_size=1, device=device)
    t0 = time.perf_counter()
    if method is Method.DETECTOR:
        detections_table(frames[:n], res, cfg, "bench")
    else:
        predictions_table(frames[:n], res, cfg, "bench")
    tm["assoc_s"] = time.perf_counter() - t0
    tm["total_s"] += tm["assoc_s"]
    return {"method": method.value, "preset": preset.value,
            "grid": f"{cfg.grid.nx}x{cfg.grid.ny}", "points": len(ds[0]["points"]),
            "precision": str(dtype).replace("torch.", "") if dtype else "fp32",
            "data_ms": 1e3 * t_data / steps, "train_step_ms": 1e3 * t_step / steps,
            "data_share_train": t_data / (t_data + t_step),
            "infer_ms": 1e3 * tm["total_s"] / n,
            "infer_data_share": tm["data_s"] / tm["total_s"],
            "infer_decode_share": tm["decode_s"] / tm["total_s"],
            "infer_assoc_share": tm["assoc_s"] / tm["total_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "nuscenes"])
    ap.add_argument("--methods", nargs="+", default=["detector"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--nsweeps", type=int, default=10)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")
    with tempfile.TemporaryDirectory() as tmp:
        ws = make_toy_workspace(Path(tmp), frames=max(args.steps + 1, 2), nsweeps=args.nsweeps,
                                cars=10, pedestrians=5, extent_m=40, ground_points=33000)
        print(f"{'method':10} {'preset':9} {'grid':8} {'points':>7} {'prec':5} "
              f"{'data ms':>8} {'step ms':>8} {'data %':>7} {'infer ms':>9} {'inf data %':>10} "
              f"{'decode %':>9} {'table/assoc %':>13}")
        for m in args.methods:
            for p in args.presets:
                r = bench(Method(m), Preset(p), ws, args.steps, args.nsweeps, device)
                print(f"{r['method']:10} {r['preset']:9} {r['grid']:8} {r['points']:7d} "
                      f"{r['precision']:5} {r['data_ms']:8.1f} {r['train_step_ms']:8.1f} "
                      f"{100 * r['data_share_train']:6.1f}% {r['infer_ms']:9.1f} "
                      f"{100 * r['infer_data_share']:9.1f}% {100 * r['infer_decode_share']:8.1f}% "
                      f"{100 * r['infer_assoc_share']:12.1f}%")


if __name__ == "__main__":
    main()
