"""The pillar encoder (PointNet over the points, max per pillar, BEV canvas), forward +
backward on real training batches: the previous implementation (before) against
`futuredet.pillars.PillarEncoder` (after), side by side in one run, with the ratio and the
largest difference of the outputs and of the weight gradients.

    python -m benchmarks.pillars --data W [--method futuredet] [--batches 4] [--repeats 5] [--step]
                                 [--set k=v ...]

Run from the repository root. W is a workspace (`fd demo --out W`); the batches are its first
train frames at `--method`'s cpu preset (batch 2, all sweeps, no copy-paste). Before: ReLU on
every point, then the per-pillar max, whose backward gathers with advanced indexing and multiplies
by a float mask, and the canvas set to 0 where no point fell. After: the per-pillar max, then
the ReLU on the cells (the same function: ReLU is monotone), gathers by `index_select` and a
`where`, the empty cells already 0.

With --step, whole training steps of `--method` are timed instead (`benchmarks.model`'s step:
network, loss, backward, clipping and AdamW; its data stage left out), the encoder's forward
switched between the two at each step, in alternating order, with the paired difference.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from benchmarks.model import STAGES, _train_step
from futuredet.config import Method, Preset, apply_overrides, make_config
from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames
from futuredet.infer import prepare_model
from futuredet.model import build_model
from futuredet.pillars import PillarEncoder, _ScatterMax, decorate, pillar_ids
from pipeline.workspace import Workspace


class _BeforeScatterMax(_ScatterMax):
    @staticmethod
    def backward(ctx, grad):
        values, index, out = ctx.saved_tensors
        return grad[index] * (values == out[index]).to(grad.dtype), None, None


def before_forward(enc: PillarEncoder, points: torch.Tensor, batch_size: int) -> torch.Tensor:
    """The previous `PillarEncoder.forward`, with `enc`'s weights."""
    g = enc.grid
    n = batch_size * g.ny * g.nx
    keep, cell = pillar_ids(points, g)
    kept = points[keep]
    x = decorate(kept.float(), cell, n, g)
    for layer in enc.layers:
        h = torch.relu(layer.norm(layer.linear(x)))
        pooled = _BeforeScatterMax.apply(h, cell, n)
        x = pooled if layer.last else torch.cat([h, pooled[cell]], 1)
    occupied = torch.bincount(cell, minlength=n) > 0
    x = torch.where(occupied[:, None], x, torch.zeros((), dtype=x.dtype))
    return enc.canvas(x, kept, cell, batch_size)


def time_steps(cfg, ds: FrameDataset, batch_ids: list[list[int]],
               repeats: int) -> dict[str, list[float]]:
    """Seconds of each training step (`benchmarks.model`'s step without its data stage) per
    variant, the variants alternating in order."""
    torch.manual_seed(0)
    model = prepare_model(build_model(cfg), torch.device("cpu")).train()
    opt = torch.optim.AdamW(model.parameters(), 1e-4)
    forwards = {"before": lambda p, b: before_forward(model.encoder, p, b),
                "after": PillarEncoder.forward.__get__(model.encoder)}

    def step(variant: str, ids: list[int]) -> float:
        model.encoder.forward = forwards[variant]
        stages = dict.fromkeys(STAGES, 0.0)
        _train_step((cfg, None, ds, model, opt), ids, torch.device("cpu"), stages)
        return sum(v for k, v in stages.items() if k != "data")

    for v in forwards:  # warm-up
        step(v, batch_ids[0])
    times: dict[str, list[float]] = {"before": [], "after": []}
    for r in range(repeats):
        for ids in batch_ids:
            for v in (("before", "after") if r % 2 == 0 else ("after", "before")):
                times[v].append(step(v, ids))
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--method", default="futuredet", choices=[m.value for m in Method])
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--step", action="store_true", help="time whole training steps")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    cfg = apply_overrides(make_config(Method(args.method), Preset.CPU), args.overrides)
    frames = load_frames(Workspace(args.data), cfg, cfg.data.train_split)
    ds = FrameDataset(frames, cfg, train=True, seed=0, database=None)
    bs = cfg.train.batch_size
    batch_ids = [[(i * bs + j) % len(ds) for j in range(bs)] for i in range(args.batches)]
    if args.step:
        times = time_steps(cfg, ds, batch_ids, args.repeats)
        diff = [a - b for a, b in zip(times["before"], times["after"])]
        med = {k: statistics.median(t) for k, t in times.items()}
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {cfg.method.value} "
              f"training steps, batch {bs}, {len(diff)} pairs")
        for name, t in med.items():
            print(f"{name:8s} {t * 1e3:8.0f} ms a step (median)")
        print(f"before − after, paired: median {statistics.median(diff) * 1e3:.0f} ms, mean "
              f"{statistics.mean(diff) * 1e3:.0f} ms; × {med['before'] / med['after']:.3f}")
        return
    batches = [collate([ds[i] for i in ids])["points"] for ids in batch_ids]
    torch.manual_seed(0)
    enc = build_model(cfg).encoder.train()
    runs = {"before": lambda p: before_forward(enc, p, bs), "after": lambda p: enc(p, bs)}

    def fwd_bwd(fn, p) -> tuple[torch.Tensor, list[torch.Tensor]]:
        out = fn(p)
        grads = torch.autograd.grad(out, list(enc.parameters()), torch.ones_like(out))
        return out.detach(), list(grads)

    # a training forward moves the BN running statistics: compare both from one state
    state = {k: v.clone() for k, v in enc.state_dict().items()}
    outs = {}
    for name, fn in runs.items():
        enc.load_state_dict(state)
        outs[name] = fwd_bwd(fn, batches[0])
    d_out = (outs["before"][0] - outs["after"][0]).abs().max().item()
    d_grad = max((a - b).abs().max().item() for a, b in zip(outs["before"][1], outs["after"][1]))
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(args.repeats):
        for p in batches:
            for name, fn in runs.items():
                t0 = time.perf_counter()
                fwd_bwd(fn, p)
                times[name].append(time.perf_counter() - t0)
    n_pts = sum(len(p) for p in batches) / len(batches)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.batches} train "
          f"batches of {bs} ({n_pts:,.0f} points a batch), forward + backward, median of "
          f"{args.repeats * args.batches} interleaved")
    med = {k: sorted(v)[len(v) // 2] * 1e3 for k, v in times.items()}
    for name, ms in med.items():
        print(f"{name:8s} {ms:8.1f} ms   × {med['before'] / ms:.2f}")
    print(f"largest |before − after|: canvas {d_out:.2e}, weight gradients {d_grad:.2e}")


if __name__ == "__main__":
    main()
