"""Where a training step's time goes: stages and op families (torch.profiler, CPU).

    python -m benchmarks.profile_step --data W [--method futuredet] [--steps 4] [--set k=v ...]

Runs `--steps` training steps (after one warm-up) of `--method` at the cpu preset on the
train frames of workspace W, with the training loop's data path (copy-paste database,
augmentation, targets) in the main process, and prints:
- stage shares: data (load points, paste, augment, targets, collate), forward, loss,
  backward, optimizer;
- the self CPU time of each op family under forward + loss + backward (convolutions and
  their backward, batch norm, the warp's splat / scatter ops, elementwise, reductions,
  copies / layout, the pillar encoder's scatter, other).
"""

from __future__ import annotations

import argparse
import collections
import re
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from futuredet.config import Method, Preset, apply_overrides, make_config
from futuredet.copypaste import build_database
from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames
from futuredet.infer import prepare_model
from futuredet.losses import detection_loss
from futuredet.model import build_model
from pipeline.workspace import Workspace

# (family, regex over the aten op name), first match wins
FAMILIES = [
    ("conv", r"conv|mkldnn_convolution|slow_conv|_convolution"),
    ("batch_norm", r"batch_norm|native_batch_norm"),
    ("scatter/index", (r"index_add|scatter|index_put|index_select|gather|nonzero|bincount|"
                       r"masked_select|index\b|take")),
    ("elementwise", (r"mul|add|sub|div|where|sigmoid|log|pow|relu|threshold|clamp|abs|exp|"
                     r"neg|round|softmax|ge|gt|lt|le|eq|ne|bitwise|logical|rsqrt|sqrt|max_pool")),
    ("reduce", r"sum|mean|amax|max|min|norm|all|any"),
    ("copy/layout", (r"copy_|contiguous|clone|cat|stack|to\b|_to_copy|empty|zeros|fill_|"
                     r"permute|view|reshape|expand|as_strided|transpose|select|slice|unsqueeze")),
]


def family(name: str) -> str:
    short = name.split("::")[-1]
    for fam, pat in FAMILIES:
        if re.search(pat, short):
            return fam
    return "other"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--method", default="futuredet")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--top", type=int, default=25, help="also print the top ops")
    args = ap.parse_args()
    cfg = apply_overrides(make_config(Method(args.method), Preset.CPU), args.overrides)
    frames = load_frames(Workspace(args.data), cfg, cfg.data.train_split)
    db = build_database(frames, cfg) if cfg.data.augment and cfg.data.copy_paste else None
    ds = FrameDataset(frames, cfg, train=True, seed=0, database=db)
    torch.manual_seed(0)
    model = prepare_model(build_model(cfg), torch.device("cpu")).train()
    opt = torch.optim.AdamW(model.parameters(), 1e-4)
    bs = cfg.train.batch_size
    stages = collections.Counter()

    def step(i: int, timed: bool) -> None:
        t0 = time.perf_counter()
        batch = collate([ds[(i * bs + j) % len(ds)] for j in range(bs)])
        t1 = time.perf_counter()
        hm, code, flow = model(batch["points"], batch["batch_size"], batch.get("map"))
        t2 = time.perf_counter()
        loss, _ = detection_loss(hm, code, batch, cfg, flow)
        t3 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t4 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        t5 = time.perf_counter()
        if timed:
            for k, v in zip(("data", "forward", "loss", "backward", "optimizer"),
                            (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                stages[k] += v

    step(0, False)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for i in range(1, args.steps + 1):
            step(i, True)
    total = sum(stages.values())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{cfg.method.value} cpu preset, batch {bs}, {args.steps} steps")
    print(f"step {1e3 * total / args.steps:.0f} ms (under the profiler)")
    for k, v in stages.items():
        print(f"  {k:10} {1e3 * v / args.steps:8.0f} ms  {100 * v / total:5.1f} %")
    fam = collections.Counter()
    ops = []
    for evt in prof.key_averages():
        if not evt.key.startswith("aten::"):
            continue
        fam[family(evt.key)] += evt.self_cpu_time_total
        ops.append((evt.self_cpu_time_total, evt.key, evt.count))
    ftotal = sum(fam.values())
    print("op families (self CPU time over all profiled code, incl. data loading):")
    for k, v in fam.most_common():
        print(f"  {k:14} {v / 1e3 / args.steps:8.0f} ms/step  {100 * v / ftotal:5.1f} %")
    print(f"top {args.top} ops:")
    for t, k, c in sorted(ops, reverse=True)[:args.top]:
        print(f"  {t / 1e3 / args.steps:8.1f} ms/step  {c // args.steps:6d}×  {k}")


if __name__ == "__main__":
    main()
