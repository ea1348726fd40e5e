"""How fast does a detector configuration learn object motion? A short, seeded probe.

Trains the detector (no copy-paste, no augmentation) on N training frames of a prepared
workspace for E passes at a constant learning rate, and after every pass prints, for the
ground-truth objects moving faster than 2 m/s, the mean error of the velocity regressed at
their centre cell and its mean predicted speed — on the training frames and on held-out
frames of the same split. A configuration that cannot perceive motion keeps |v_pred| near 0
(the static majority's answer) however low the training loss goes.

    python scripts/research/motion_probe.py --data ws/demo --frames 64 --epochs 6 \
        --set vel_code_weight=2.0 --set time_bins=5 --set corr_step=4
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from futuredet.config import Method, apply_overrides, make_config
from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames
from futuredet.infer import autocast_dtype, prepare_model
from futuredet.losses import detection_loss
from futuredet.model import build_model
from pipeline.workspace import Workspace


def moving_velocity_error(model, items: list[dict], cfg, dtype) -> tuple[float, float, int]:
    """(mean |v_pred − v_gt| (m/s), mean |v_pred| (m/s), count) over objects faster than 2 m/s
    at their step-0 centre cells."""
    model.eval()
    err = speed = 0.0
    count = 0
    with torch.no_grad():
        for k in range(0, len(items), 4):
            batch = collate(items[k:k + 4])
            with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
                _, code, _ = model(batch["points"], batch["batch_size"])
            c = code.float()[:, 0]  # (B, C, D, H, W)
            b, cn, d, h, w = c.shape
            ind, mask = batch["ind"][:, 0], batch["mask"][:, 0].bool()  # (B, C, K)
            pred = torch.gather(c.reshape(b, cn, d, h * w), 3,
                                ind[:, :, None, :].expand(-1, -1, d, -1)).permute(0, 1, 3, 2)
            vs = cfg.target.vel_scale_mps
            vp = pred[mask][:, 8:10] * vs
            vt = batch["code"][:, 0][mask][:, 8:10] * vs
            moving = vt.norm(dim=1) > 2.0
            err += float((vp - vt)[moving].norm(dim=1).sum())
            speed += float(vp[moving].norm(dim=1).sum())
            count += int(moving.sum())
    model.train()
    return err / max(count, 1), speed / max(count, 1), count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--heldout", type=int, default=12)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()

    torch.manual_seed(args.seed)
    cfg = apply_overrides(make_config(Method.DETECTOR), ["augment=false", *args.overrides])
    frames = load_frames(Workspace(args.data), cfg, cfg.data.train_split)
    order = np.random.default_rng(args.seed).permutation(len(frames))
    train = [frames[i] for i in order[:args.frames]]
    held = [frames[i] for i in order[-args.heldout:]]
    ds = FrameDataset(train, cfg, train=True)
    held_items = [FrameDataset(held, cfg, train=True)[i] for i in range(len(held))]
    probe_items = [ds[i] for i in range(min(12, len(train)))]
    dev = torch.device("cpu")
    dtype = autocast_dtype(cfg, dev)
    model = prepare_model(build_model(cfg), dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=cfg.train.weight_decay)
    t0, step = time.perf_counter(), 0
    for epoch in range(args.epochs):
        perm = np.random.default_rng([args.seed, epoch]).permutation(len(train))
        for k in range(0, len(perm), cfg.train.batch_size):
            batch = collate([ds[i] for i in perm[k:k + cfg.train.batch_size]])
            with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
                hm, code, flow = model(batch["points"], batch["batch_size"])
            loss, parts = detection_loss(hm, code, batch, cfg, flow)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            opt.step()
            step += 1
        tr = moving_velocity_error(model, probe_items, cfg, dtype)
        he = moving_velocity_error(model, held_items, cfg, dtype)
        print(json.dumps({"epoch": epoch, "step": step, "loss": round(parts["loss"], 3),
                          "train_err_mps": round(tr[0], 2), "train_speed_mps": round(tr[1], 2),
                          "heldout_err_mps": round(he[0], 2),
                          "heldout_speed_mps": round(he[1], 2), "movers": he[2],
                          "elapsed_s": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
