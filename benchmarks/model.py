"""Training-step and inference latency of the learned models, and the data-loading share.

    python -m benchmarks.model [--presets cpu nuscenes] [--methods detector futuredet]
                               [--steps 3] [--nsweeps 10] [--device cpu]
    python -m benchmarks.model --run RUN --data W [--frames 20]   # a trained FutureDet run

Run from the repository root: the toy world is the test fixture `tests/toyworld.py`, imported
as `tests.toyworld` (`tests` and `benchmarks` are namespace packages there).

With --run, a trained FutureDet run is timed per frame on the first val frames of W: the
network, the decoding (per-step peaks), and the backcast association, which is also run by a
per-detection Python loop (the reference implementation's style) on the same peaks, with the
ratio; both must give the same trajectories.

Frames come from a toy workspace with ~34k points per sweep (nuScenes-like density), so the
numbers include reading `nsweeps` point files and building targets. "table/assoc" is the
share of inference spent turning decoded peaks into the output table (FutureDet: backcast
association; detector: detections rows).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from futuredet.config import Method, Preset, apply_overrides, make_config
from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames
from futuredet.infer import (
    associate_steps,
    autocast_dtype,
    class_gates,
    detections_table,
    load_run,
    predict,
    predictions_table,
    prepare_model,
)
from futuredet.losses import detection_loss
from futuredet.model import build_model
from pipeline.workspace import Workspace
from tests.toyworld import make_toy_workspace


def bench(method: Method, preset: Preset, ws: Path, steps: int, nsweeps: int,
          device: torch.device, overrides: tuple[str, ...] = ()) -> dict:
    cfg = apply_overrides(make_config(method, preset),
                          [f"nsweeps={nsweeps}", "batch_size=1", *overrides])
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
            hm, code, flow = model(batch["points"], 1)
        loss, _ = detection_loss(hm, code, batch, cfg, flow)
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


def naive_associate(res: list[dict], cfg) -> list[tuple[int, ...]]:
    """Reference-style backcast association: a Python loop over every detection of every step
    and every candidate of the previous step. Returns each surviving chain as step indices."""
    dt = cfg.data.step_dt_s
    gates = class_gates(cfg)
    s_n = len(res)
    chains = []
    for j in range(len(res[-1]["scores"])):
        chain, cur, ok = [j], j, True
        for s in range(s_n - 1, 0, -1):
            box, lab = res[s]["boxes"][cur], int(res[s]["labels"][cur])
            bx, by = box[0] + box[7] * dt, box[1] + box[8] * dt
            best, best_d = -1, float("inf")
            for k in range(len(res[s - 1]["scores"])):
                if int(res[s - 1]["labels"][k]) != lab:
                    continue
                p = res[s - 1]["boxes"][k]
                d = ((p[0] - bx) ** 2 + (p[1] - by) ** 2) ** 0.5
                if d < best_d:
                    best, best_d = k, d
            if best < 0 or not best_d < gates[lab]:
                ok = False
                break
            chain.append(best)
            cur = best
        if ok:
            chains.append(tuple(reversed(chain)))
    return chains


def bench_run(run: Path, data: Path, frames_n: int, device: torch.device) -> dict:
    """Per-frame latency of a trained FutureDet run: network, decoding, association (ours and
    the naive loop)."""
    cfg, model = load_run(run, device)
    if cfg.method is not Method.FUTUREDET:
        raise SystemExit(f"{run} is a {cfg.method.value} run; --run needs a FutureDet run")
    frames = load_frames(Workspace(data), cfg, cfg.data.val_split)[:frames_n]
    predict(model, frames[:1], cfg, batch_size=1, device=device)  # warm-up
    res, tm = predict(model, frames, cfg, batch_size=1, device=device)
    t_ours = t_naive = 0.0
    peaks = chains = 0
    for r in res:
        t0 = time.perf_counter()
        tr = associate_steps(r, cfg)
        t1 = time.perf_counter()
        ref = naive_associate(r, cfg)
        t2 = time.perf_counter()
        t_ours += t1 - t0
        t_naive += t2 - t1
        if int(tr.from_chain.sum()) != len(ref):
            raise SystemExit(f"association mismatch: {int(tr.from_chain.sum())} vs {len(ref)}")
        peaks += sum(len(x["scores"]) for x in r)
        chains += len(ref)
    n = len(frames)
    total = tm["model_s"] + tm["decode_s"] + tm["data_s"] + t_ours
    return {"frames": n, "peaks_per_frame": peaks / n, "chains_per_frame": chains / n,
            "data_ms": 1e3 * tm["data_s"] / n, "network_ms": 1e3 * tm["model_s"] / n,
            "decode_ms": 1e3 * tm["decode_s"] / n, "assoc_ms": 1e3 * t_ours / n,
            "assoc_naive_ms": 1e3 * t_naive / n, "assoc_ratio": t_naive / max(t_ours, 1e-12),
            "total_ms": 1e3 * total / n, "decode_share": tm["decode_s"] / total,
            "assoc_share": t_ours / total}


def bench_parser(doc: str, methods: list[str]) -> argparse.ArgumentParser:
    """The options of the toy-world benchmarks (this one and `benchmarks.encoder`)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "nuscenes"])
    ap.add_argument("--methods", nargs="+", default=methods)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--nsweeps", type=int, default=10)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    return ap


def bench_workspace(root: Path, steps: int, nsweeps: int) -> Path:
    """The toy world `bench` reads: ~34k points per sweep (nuScenes-like density)."""
    return make_toy_workspace(root, frames=max(steps + 1, 2), nsweeps=nsweeps, cars=10,
                              pedestrians=5, extent_m=40, ground_points=33000)


def main() -> None:
    ap = bench_parser(__doc__, ["detector"])
    ap.add_argument("--run", type=Path, help="a trained FutureDet run folder")
    ap.add_argument("--data", type=Path, help="the workspace of --run's frames")
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args()
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}")
    if args.run:
        if not args.data:
            raise SystemExit("--run needs --data")
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v
                          for k, v in bench_run(args.run, args.data, args.frames,
                                                device).items()}))
        return
    with tempfile.TemporaryDirectory() as tmp:
        ws = bench_workspace(Path(tmp), args.steps, args.nsweeps)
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
