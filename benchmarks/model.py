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
    memory_format,
    predict,
    predictions_table,
    prepare_model,
    workspace_point_cache,
)
from futuredet.losses import detection_loss
from futuredet.model import build_model, compile_dense
from pipeline.workspace import Workspace
from tests.toyworld import make_toy_workspace

# the code paths compared side by side: the previous default (channels_last, sweeps read from
# their files, eager), the current default (layout by CPU, the point cache), and the current
# default with the cheaper heads at the head resolution (1 × 1 step conv, 16-channel per-step
# head convs: faster, less accurate, docs/results/training_speed.md)
VARIANTS = {"before": ["train.memory_format=channels_last", "data.point_cache=false"],
            "after": [],
            "step-kernel-1": ["model.step_kernel=1"],
            "cheap-heads": ["model.step_kernel=1", "model.head_conv_channels=16"]}
STAGES = ("data", "forward", "loss", "backward", "optimizer")


def _variant(method: Method, preset: Preset, ws: Path, nsweeps: int, overrides: list[str],
             device: torch.device, frames_used: int):
    cfg = apply_overrides(make_config(method, preset), [f"nsweeps={nsweeps}", *overrides])
    frames = load_frames(Workspace(ws), cfg, "train")
    cache = workspace_point_cache(cfg, ws)
    ds = FrameDataset(frames, cfg, train=True, point_cache=cache)
    torch.manual_seed(0)
    model = prepare_model(build_model(cfg), device)
    if cfg.train.compile:
        compile_dense(model)
    if cache is not None:  # a warm cache, as in every epoch after the first
        for f in frames[:frames_used]:
            cache.load(f, cfg)
    return cfg, frames, ds, model, torch.optim.AdamW(model.parameters(), 1e-4)


def _train_step(v, batch_ids, device, times: dict) -> None:
    cfg, _, ds, model, opt = v
    dtype = autocast_dtype(cfg, device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    model.train()
    t = [time.perf_counter()]
    batch = collate([ds[i] for i in batch_ids])
    batch = {k: x.to(device) if torch.is_tensor(x) else x for k, x in batch.items()}
    t.append(time.perf_counter())
    with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
        hm, code, flow = model(batch["points"], batch["batch_size"], batch.get("map"))
    sync()
    t.append(time.perf_counter())
    loss, _ = detection_loss(hm, code, batch, cfg, flow)
    sync()
    t.append(time.perf_counter())
    opt.zero_grad(set_to_none=True)
    loss.backward()
    sync()
    t.append(time.perf_counter())
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
    opt.step()
    sync()
    t.append(time.perf_counter())
    for k, a, b in zip(STAGES, t, t[1:]):
        times[k] += b - a


def bench(method: Method, preset: Preset, ws: Path, steps: int, nsweeps: int,
          device: torch.device, variants: dict[str, list[str]], batch_size: int = 2) -> dict:
    """Training-step stages and inference latency of each variant on the same frames; the
    variants' steps are interleaved, so a load change on the machine hits them alike."""
    built = {name: _variant(method, preset, ws, nsweeps, ov, device, (steps + 1) * batch_size)
             for name, ov in variants.items()}
    n = len(next(iter(built.values()))[1])
    times = {name: dict.fromkeys(STAGES, 0.0) for name in built}
    for i in range(steps + 1):
        ids = [(i * batch_size + j) % n for j in range(batch_size)]
        for name, v in built.items():
            scratch = dict.fromkeys(STAGES, 0.0)
            _train_step(v, ids, device, scratch if i == 0 else times[name])  # 0: warm-up
    out = {}
    for name, (cfg, frames, _, model, _) in built.items():
        k = min(len(frames), steps)
        predict(model, frames[:1], cfg, batch_size=1, device=device,
                point_cache=workspace_point_cache(cfg, ws))  # warm-up
        res, tm = predict(model, frames[:k], cfg, batch_size=1, device=device,
                          point_cache=workspace_point_cache(cfg, ws))
        t0 = time.perf_counter()
        (detections_table if method is Method.DETECTOR else predictions_table)(
            frames[:k], res, cfg, "bench")
        table_s = time.perf_counter() - t0
        step = sum(times[name].values()) / steps
        out[name] = {"step_ms": 1e3 * step, "infer_ms": 1e3 * (tm["total_s"] + table_s) / k,
                     "points": len(built[name][2][0]["points"]), "grid": f"{cfg.grid.nx}x{cfg.grid.ny}",
                     "precision": str(autocast_dtype(cfg, device) or "fp32").replace("torch.", ""),
                     "layout": str(memory_format(cfg, device)).replace("torch.", ""),
                     **{f"{s}_share": times[name][s] / steps / step for s in STAGES}}
    return out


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a trained FutureDet run folder")
    ap.add_argument("--data", type=Path, help="the workspace of --run's frames (without --run: "
                    "train frames to time instead of a toy world)")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--presets", nargs="+", default=["cpu"])
    ap.add_argument("--methods", nargs="+", default=["detector", "faf", "futuredet"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--nsweeps", type=int, default=10)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--compile", action="store_true",
                    help="also time the current default with train.compile=true")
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
    variants = {k: v for k, v in VARIANTS.items() if k in args.variants}
    if args.compile:
        variants["after+compile"] = ["train.compile=true"]
    with tempfile.TemporaryDirectory() as tmp:
        ws = args.data or bench_workspace(Path(tmp), args.steps, args.nsweeps)
        print_side_by_side(args.methods, args.presets, ws, args.steps, args.nsweeps, device,
                           variants)


def bench_workspace(root: Path, steps: int, nsweeps: int) -> Path:
    """The toy world of the side-by-side benchmarks: ~34k points per sweep (nuScenes-like)."""
    return make_toy_workspace(root, frames=max(2 * steps + 2, 2), nsweeps=nsweeps, cars=10,
                              pedestrians=5, extent_m=40, ground_points=33000)


def print_side_by_side(methods: list[str], presets: list[str], ws: Path, steps: int,
                       nsweeps: int, device: torch.device, variants: dict[str, list[str]]) -> None:
    """`bench` of every method × preset, one row per variant, ratios to the first variant."""
    print(f"{'method':10} {'preset':9} {'variant':14} {'layout':14} {'prec':5} "
          f"{'step ms':>8} {'ratio':>6} " + " ".join(f"{s[:5] + ' %':>7}" for s in STAGES)
          + f" {'infer ms':>9} {'ratio':>6}")
    for m in methods:
        for p in presets:
            res = bench(Method(m), Preset(p), ws, steps, nsweeps, device, variants)
            ref = next(iter(res.values()))
            for name, r in res.items():
                print(f"{m:10} {p:9} {name:14} {r['layout']:14} {r['precision']:5} "
                      f"{r['step_ms']:8.0f} {ref['step_ms'] / r['step_ms']:5.2f}x "
                      + " ".join(f"{100 * r[s + '_share']:6.1f}%" for s in STAGES)
                      + f" {r['infer_ms']:9.0f} {ref['infer_ms'] / r['infer_ms']:5.2f}x")


if __name__ == "__main__":
    main()
