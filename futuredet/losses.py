"""Training losses of the learned models: CenterPoint focal and regression losses, dense
velocity targets, the warped recurrence's displacement-mode loss and their weighted total.

Head outputs: hm (B, S, C, H, W), code (B, S, C, D, H, W), flow (B, S−1, M, 3, H, W); the
batch holds the targets of `futuredet.targets.build_targets`, stacked.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from futuredet.config import Config
from futuredet.targets import code_weights, velocity_mask
from futuredet.warp import constant_velocity_base


def focal_loss(logits: torch.Tensor, target: torch.Tensor, ind: torch.Tensor,
               mask: torch.Tensor) -> torch.Tensor:
    """CenterPoint's penalty-reduced focal loss per (batch-summed) class map.

    logits, target: (B, S, C, H, W); ind, mask: (B, S, C, K). Returns (S, C) losses, each
    normalised by its number of objects."""
    p = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    neg = (torch.log(1 - p) * p.pow(2) * (1 - target).pow(4)).flatten(3).sum(3)  # (B, S, C)
    p_pos = torch.gather(p.flatten(3), 3, ind)
    pos = (torch.log(p_pos) * (1 - p_pos).pow(2) * mask).sum(3)
    n = mask.sum(dim=(0, 3))
    return -(pos.sum(0) + neg.sum(0)) / n.clamp(min=1)


def _velocity_penalty(diff: torch.Tensor, beta: float) -> torch.Tensor:
    """|error| → L1 (beta = 0) or Huber with a quadratic core below beta."""
    if beta <= 0:
        return diff
    return torch.where(diff < beta, 0.5 * diff ** 2 / beta, diff - 0.5 * beta)


def dense_velocity_loss(code: torch.Tensor, batch: dict, cfg: Config) -> torch.Tensor:
    """Velocity loss on every cell of `vel_w` (see targets.build_targets), normalised by the
    number of objects like the centre losses. code: (B, S, C, D, H, W) → (S, C)."""
    vel = velocity_mask(cfg).to(code.device)
    pred = code[:, :, :, vel].float()  # (B, S, C, V, H, W)
    diff = (pred - batch["vel_map"]).abs()
    wts = code_weights(cfg).to(code.device)[vel]  # (V,)
    pen = _velocity_penalty(diff, cfg.target.vel_huber_beta) * wts[:, None, None]
    pen = pen.sum(3) * batch["vel_w"]
    n = batch["mask"].sum(dim=(0, 3))
    return pen.sum(dim=(0, 3, 4)) / (n + 1e-4)


def regression_loss(code: torch.Tensor, batch: dict, cfg: Config) -> torch.Tensor:
    """Weighted L1 on the codes at object cells. code: (B, S, C, D, H, W) → (S, C) losses.
    With dense velocity targets in `batch`, the velocity entries are left to
    `dense_velocity_loss`."""
    b, s, c, d, h, w = code.shape
    ind = batch["ind"]  # (B, S, C, K)
    flat = code.float().reshape(b, s, c, d, h * w)
    pred = torch.gather(flat, 4, ind[:, :, :, None, :].expand(-1, -1, -1, d, -1))
    pred = pred.permute(0, 1, 2, 4, 3)  # (B, S, C, K, D)
    wt = batch["weight"] * batch["mask"][..., None]
    diff = (pred - batch["code"]).abs()
    vel = velocity_mask(cfg).to(code.device)
    if cfg.target.vel_huber_beta > 0:
        # velocities: Huber instead of L1. Most objects are static, their velocity error sits
        # near 0, and under L1 each still pushes with a full-size random-sign gradient that
        # drowns the few moving objects; a quadratic core lets the movers dominate.
        diff = torch.where(vel, _velocity_penalty(diff, cfg.target.vel_huber_beta), diff)
    cw = code_weights(cfg).to(code.device)
    if "vel_map" in batch:
        cw = torch.where(vel, torch.zeros((), device=cw.device), cw)
    err = diff * wt * cw
    n = batch["mask"].sum(dim=(0, 3))
    return err.sum(dim=(0, 3, 4)) / (n + 1e-4)


def warp_loss(flow: torch.Tensor, batch: dict, cfg: Config, base0: torch.Tensor) -> torch.Tensor:
    """Displacement-mode loss of the warped recurrence. flow (B, S−1, M, 3, H, W) → (S−1,).

    On object cells (`flow_w` > 0) the best mode's (Huber) error plus the cross-entropy of the
    mode logits towards it (winner takes all, so modes can specialise to distinct futures);
    on the other cells of step 0 every mode is pulled towards the constant-velocity base
    base0 (B, 2, H, W; `constant_velocity_base`) with `target.warp_bg_weight`:
    their residual towards 0. A pull of the displacement itself to 0 would fight the base on
    the many cells around a moving car that are outside `warp_radius` yet above `futuredet.warp.BASE_HEAT`, and
    the 1×1 residual head would carry that brake onto the car (measured: chains at
    along-track 0.84 of the true distance). Not at later steps: there the features sit where
    the chain put them, often a metre or two off the truth, and a pull there would teach the
    warp to stop objects that drift. Normalised by the number of objects like the other
    losses."""
    t = cfg.target
    pred, logits = flow[:, :, :, :2], flow[:, :, :, 2]
    err = _velocity_penalty((pred - batch["flow_map"][:, :, None]).abs(), t.vel_huber_beta).sum(3)
    best, win = err.min(2)  # (B, S−1, H, W)
    obj = batch["flow_w"]
    ce = F.cross_entropy(logits.transpose(1, 2), win, reduction="none") if logits.shape[2] > 1 else 0.0
    per_cell = obj * (best + t.warp_mode_weight * ce)
    bg_err = _velocity_penalty((pred[:, 0] - base0[:, None]).abs(), t.vel_huber_beta).sum(2)
    per_cell[:, 0] = per_cell[:, 0] + (1 - obj[:, 0]) * t.warp_bg_weight * bg_err.mean(1)
    n = batch["mask"][:, :-1].sum(dim=(0, 2, 3))
    return per_cell.sum(dim=(0, 2, 3)) / (n + 1e-4)


def detection_loss(hm: torch.Tensor, code: torch.Tensor, batch: dict, cfg: Config,
                   flow: torch.Tensor | None = None):
    """Total loss (summed over classes, a weighted mean over steps: `target.step0_weight` for
    step 0, 1 for each future step) and its parts (floats, plain means over steps)."""
    hm_l = focal_loss(hm, batch["hm"], batch["ind"], batch["mask"])
    reg_l = regression_loss(code, batch, cfg)
    if "vel_map" in batch:
        reg_l = reg_l + dense_velocity_loss(code, batch, cfg)
    t = cfg.target
    steps = torch.ones(hm_l.shape[0], device=hm_l.device)
    steps[0] = t.step0_weight
    steps = steps / steps.sum()
    total = ((t.hm_weight * hm_l + t.loc_weight * reg_l).sum(1) * steps).sum()
    parts = {"hm_loss": float(hm_l.sum(1).mean().detach()),
             "reg_loss": float(reg_l.sum(1).mean().detach())}
    if flow is not None:
        base0, _ = constant_velocity_base(hm[:, 0], code[:, 0])
        wl = warp_loss(flow.float(), batch, cfg, base0).mean()
        total = total + t.warp_weight * wl
        parts["warp_loss"] = float(wl.detach())
    return total, {"loss": float(total.detach()), **parts}
