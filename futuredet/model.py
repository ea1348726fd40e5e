"""PointPillars + BEV backbone/neck + CenterPoint heads, one head set per step (t only for the
detector and FaF*, t … t+6 for FutureDet), with the losses.

Outputs: hm (B, S, C, H, W) heatmap logits, code (B, S, C, D, H, W) regression codes
(see `futuredet.targets`) and, with FutureDet's warped recurrence, flow (B, S−1, M, 3, H, W):
per step i−1 → i, M displacement modes (dx, dy in vel_scale_mps · step_dt_s units, mode
logit) at every cell, else None. S steps, C classes, H × W the output grid.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from futuredet.config import Config, Method, WarpCarry
from futuredet.pillars import PillarEncoder
from futuredet.targets import VEL, code_dim, code_weights, velocity_mask

# CenterPoint uses 0.01 for ~100k-step schedules; short CPU schedules need faster statistics
BN_MOMENTUM = 0.1
# cells whose step-0 heat is below this keep a zero constant-velocity base in the warp
BASE_HEAT = 0.05
# cells whose strongest arrival has less objectness than this carry no displacement on
CARRY_MIN_OBJECTNESS = 1e-2


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1,
             dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=dilation * (k // 2),
                                   dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout, eps=1e-3, momentum=BN_MOMENTUM), nn.ReLU(inplace=True))


class Backbone(nn.Module):
    """PointPillars RPN: strided blocks, each resampled to `out_stride` and concatenated."""

    def __init__(self, cin: int, cfg: Config):
        super().__init__()
        m = cfg.model
        self.blocks, self.ups = nn.ModuleList(), nn.ModuleList()
        stride = 1
        for n, s, c, u in zip(m.layer_nums, m.layer_strides, m.layer_channels, m.up_channels):
            stride *= s
            self.blocks.append(nn.Sequential(_conv_bn(cin, c, 3, s),
                                             *[_conv_bn(c, c) for _ in range(n)]))
            if stride >= m.out_stride:
                f = stride // m.out_stride
                up: nn.Module = nn.Sequential(
                    nn.ConvTranspose2d(c, u, f, stride=f, bias=False) if f > 1
                    else nn.Conv2d(c, u, 1, bias=False),
                    nn.BatchNorm2d(u, eps=1e-3, momentum=BN_MOMENTUM), nn.ReLU(inplace=True))
            else:
                up = _conv_bn(c, u, m.out_stride // stride, m.out_stride // stride)
                up[0].padding = (0, 0)
            self.ups.append(up)
            cin = c
        self.out_channels = sum(m.up_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        for block, up in zip(self.blocks, self.ups):
            x = block(x)
            outs.append(up(x))
        return torch.cat(outs, 1)


def _splat_destinations(disp: torch.Tensor):
    """disp (B, M, 2, H, W) in cells → the rounded step (B, M, 2, H, W), destination column
    and row (B, M, H, W) and whether the destination is on the grid (B, M, H, W)."""
    h, w = disp.shape[-2:]
    step = torch.round(disp.detach()).long()
    ys, xs = torch.meshgrid(torch.arange(h, device=disp.device),
                            torch.arange(w, device=disp.device), indexing="ij")
    tx, ty = xs + step[:, :, 0], ys + step[:, :, 1]
    return step, tx, ty, (tx >= 0) & (tx < w) & (ty >= 0) & (ty < h)


def forward_splat(src: torch.Tensor, disp: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Forward splatting: every cell's features added to the cell it moves to, per mode.

    src (B, M, F, H, W) features per mode; disp (B, M, 2, H, W) displacements in cells (x, y),
    rounded to the nearest cell; weight (B, M, H, W). Returns (B, F, H, W): Σ over modes and
    cells of weight · src at the destinations; what leaves the grid is dropped. Differentiable
    in src and weight (the displacement is learnt from its own targets). Cells that stay put
    are summed densely; only the moving ones (a few per object) go through a scatter."""
    b, _, f, h, w = src.shape
    step, tx, ty, on_grid = _splat_destinations(disp)
    vals = src.float() * weight.float()[:, :, None]  # (B, M, F, H, W)
    still = (step == 0).all(2)  # (B, M, H, W)
    out = (vals * still[:, :, None]).sum(1)  # (B, F, H, W)
    moving = ~still & on_grid
    bi, mi, yi, xi = torch.nonzero(moving, as_tuple=True)
    if len(bi) == 0:
        return out
    dest = (bi * h + ty[bi, mi, yi, xi]) * w + tx[bi, mi, yi, xi]
    moved = vals.permute(0, 1, 3, 4, 2)[bi, mi, yi, xi]  # (N, F)
    flat = out.permute(0, 2, 3, 1).reshape(b * h * w, f).index_add(0, dest, moved)
    return flat.view(b, h, w, f).permute(0, 3, 1, 2)


def constant_velocity_base(hm0: torch.Tensor,
                           code0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Step-0 heatmap logits (B, C, H, W) and codes (B, C, D, H, W) → the warp's base
    displacement code for step 0 → 1 (B, 2, H, W): the velocity code of the likeliest class,
    0 where its heat is below BASE_HEAT (the velocity head is trained near objects only, so
    background stays put), and the objectness (B, H, W), its heat. Both detached."""
    heat, best = hm0.detach().float().max(1)
    vel = code0[:, :, VEL].detach().float()  # (B, C, 2, H, W)
    base = torch.gather(vel, 1, best[:, None, None].expand(-1, 1, 2, -1, -1))[:, 0]
    objectness = torch.sigmoid(heat)
    return base * (objectness > BASE_HEAT)[:, None], objectness


def strongest_arrival(score: torch.Tensor, code: torch.Tensor,
                      disp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per destination cell, the displacement code of the strongest arrival.

    score (B, M, H, W) ≥ 0 per mode and source cell; code (B, M, 2, H, W); disp
    (B, M, 2, H, W) in cells, rounded to the nearest cell like `forward_splat`. Returns code
    (B, 2, H, W), the code of the arrival with the highest score (the mean over ties), and
    that score (B, H, W); 0 where nothing arrives. Differentiable in code.

    An average of the arrivals would let a car's outer cells — lower objectness, a weaker or
    gated velocity, landing on its centre's destination — slow the carried velocity a little
    at every step; the strongest arrival is the object's own peak wherever that lands."""
    b, m, h, w = score.shape
    _, tx, ty, valid = _splat_destinations(disp)
    bi = torch.arange(b, device=score.device)[:, None, None, None].expand(b, m, h, w)
    dest = ((bi * h + ty) * w + tx)[valid]
    s = score.detach().float()[valid]
    best = torch.zeros(b * h * w, device=score.device).scatter_reduce(0, dest, s, "amax")
    win = (s >= best[dest]) & (s > 0)
    dest_win = dest[win]
    count = torch.zeros(b * h * w, device=score.device).index_add(
        0, dest_win, torch.ones_like(s[win]))
    summed = torch.zeros(b * h * w, 2, device=score.device).index_add(
        0, dest_win, code.float().permute(0, 1, 3, 4, 2)[valid][win])
    out = (summed / count.clamp(min=1)[:, None]).view(b, h, w, 2).permute(0, 3, 1, 2)
    return out, best.view(b, h, w)


class StepHeads(nn.Module):
    """Shared conv, then per step a feature map and per class a heatmap + code head.

    With `model.recurrent` (FutureDet), step i > 0's features are a conv of the shared features
    concatenated with a shallow conv block applied to step i−1's features. With
    `model.warp_modes` M > 0 that block's output is first forward-splatted along M predicted
    displacement modes (weighted by their softmax), together with the splatted objectness and
    displacement, so step i sees step i−1's objects where they have moved to."""

    def __init__(self, cin: int, cfg: Config):
        super().__init__()
        m = cfg.model
        self.num_steps, self.num_classes, self.code_dim = (cfg.num_steps, len(cfg.data.classes),
                                                           code_dim(cfg))
        self.recurrent = m.recurrent and self.num_steps > 1
        hc, c_n = m.head_channels, self.num_classes
        self.shared = _conv_bn(cin, hc)
        self.rec = nn.ModuleList()
        self.step_conv = nn.ModuleList()
        self.flow = nn.ModuleList()
        self.warp_modes = m.warp_modes if self.recurrent else 0
        self.warp_max_code = m.warp_max_code
        self.warp_carry = m.warp_carry
        self.code_to_cells = cfg.target.vel_scale_mps * cfg.data.step_dt_s / cfg.out_cell_m
        if self.recurrent:
            for _ in range(1, self.num_steps):
                rc, d = m.recurrent_channels, m.recurrent_dilation
                # d > 1: a second, dilated conv widens the shift step i can make w.r.t. step
                # i−1 from ±1 to ±(1 + d) cells (a car at 10 m/s moves 6 cells per step)
                self.rec.append(_conv_bn(hc, rc) if d == 1 else
                                nn.Sequential(_conv_bn(hc, rc), _conv_bn(rc, rc, dilation=d)))
                extra = 3 if self.warp_modes else 0  # splatted objectness and displacement
                self.step_conv.append(_conv_bn(hc + rc + extra, hc))
                if self.warp_modes:
                    out = nn.Conv2d(rc, 3 * self.warp_modes, 1)
                    # small random residuals: constant velocity at first, modes not identical
                    # (winner-takes-all would train only the first of identical modes)
                    nn.init.normal_(out.weight, std=1e-3)
                    nn.init.zeros_(out.bias)
                    self.flow.append(out)  # on the recurrent block's output
        per = 1 + self.code_dim
        self.heads = nn.ModuleList()
        for _ in range(self.num_steps):
            # per-class heads as one conv + a grouped 1×1: identical to C separate heads
            head = nn.Sequential(_conv_bn(hc, c_n * m.head_conv_channels),
                                 nn.Conv2d(c_n * m.head_conv_channels, c_n * per, 1, groups=c_n))
            with torch.no_grad():
                bias = head[1].bias.view(c_n, per)
                bias.zero_()
                bias[:, 0] = -math.log((1 - 0.1) / 0.1)  # CenterPoint heatmap prior
            self.heads.append(head)

    def run_steps(self, shared: torch.Tensor):
        """Shared features (B, hc, H, W) → per-step features [(B, hc, H, W)] × S, heatmap
        logits [(B, C, H, W)] × S, codes [(B, C, D, H, W)] × S and the flow or None.

        Warped recurrence: mode m's displacement from step i−1 to i is a predicted residual on
        a constant-velocity base — at step 0 the step-0 velocity of the most likely class at
        the cell, later the displacement that brought the splatted features to the cell — so
        an untrained warp already moves objects like constant velocity and the modes learn the
        departures from it (turns, stops, the alternatives of a multi-future world)."""
        b, _, h, w = shared.shape
        feats, hms, codes, flows = [shared], [], [], []
        carried_code = objectness = None
        for i in range(self.num_steps):
            o = self.heads[i](feats[i]).view(b, self.num_classes, 1 + self.code_dim, h, w)
            hms.append(o[:, :, 0])
            codes.append(o[:, :, 1:])
            if i + 1 == self.num_steps:
                break
            if not self.recurrent:
                feats.append(shared)
                continue
            prev = self.rec[i](feats[i])
            if self.warp_modes:
                if i == 0:
                    base, objectness = constant_velocity_base(hms[0], codes[0])
                else:
                    base = carried_code
                res = self.flow[i](prev).float().view(b, self.warp_modes, 3, h, w)
                fl = torch.cat([res[:, :, :2] + base[:, None], res[:, :, 2:]], 2)
                flows.append(fl)
                prev, objectness, carried_code = self.warp(prev, fl, objectness)
            feats.append(self.step_conv[i](torch.cat([shared, prev], 1)))
        return feats, hms, codes, (torch.stack(flows, 1) if flows else None)

    def warp(self, prev: torch.Tensor, flow: torch.Tensor, objectness: torch.Tensor):
        """One warped step: recurrent features prev (B, F, H, W), flow (B, M, 3, H, W) (the
        displacement codes and mode logit of each mode), objectness (B, H, W) of the cells.
        Returns the moved features (B, F + 3, H, W) — splatted features, the objectness and the
        carried displacement code at each destination — that objectness (B, H, W) and the
        carried code (B, 2, H, W), detached: the next step's constant-velocity base."""
        m = self.warp_modes
        code = flow[:, :, :2].clamp(-self.warp_max_code, self.warp_max_code)
        prob = torch.softmax(flow[:, :, 2], 1)  # (B, M, H, W)
        cells = code * self.code_to_cells
        src = prev.float()[:, None].expand(-1, m, -1, -1, -1)  # every mode carries the features
        if self.warp_carry is WarpCarry.STRONGEST:
            moved = forward_splat(src, cells, prob)
            # each destination takes the displacement and objectness of its strongest arrival
            # (objectness × mode probability relative to the cell's best mode), so neither
            # static road nor a car's own outer cells dilute what is carried on
            score = objectness[:, None] * prob / prob.amax(1, keepdim=True)
            arrived, objectness = strongest_arrival(score, code, cells)
            arrived = arrived * (objectness > CARRY_MIN_OBJECTNESS)[:, None]
            moved = torch.cat([moved, objectness[:, None], arrived], 1)
        else:  # MEAN: the objectness-weighted mean of what arrives
            obj = objectness[:, None, None].expand(-1, m, 1, -1, -1)
            moved = forward_splat(torch.cat([src, obj, obj * code], 2), cells, prob)
            mass = moved[:, -3].detach()
            arrived = (moved[:, -2:] / mass[:, None].clamp(min=1e-3)
                       * (mass > CARRY_MIN_OBJECTNESS)[:, None])
            objectness = mass.clamp(max=1.0)
        out = moved.to(prev.dtype).contiguous(memory_format=torch.channels_last)
        return out, objectness, arrived.detach()

    def forward(self, x: torch.Tensor):
        """(B, cin, H, W) → hm (B, S, C, H, W), code (B, S, C, D, H, W), flow or None."""
        _, hms, codes, flow = self.run_steps(self.shared(x))
        return torch.stack(hms, 1), torch.stack(codes, 1), flow


class Detector(nn.Module):
    """(N, 6) batched points (batch index first) → (hm, code, flow) head outputs."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        self.encoder = PillarEncoder(cfg.grid, m.pfn_channels, m.time_bins, m.time_bin_s,
                                     m.corr_step, m.corr_radius, m.time_min_z_m)
        self.backbone = Backbone(self.encoder.out_channels, cfg)
        self.heads = StepHeads(self.backbone.out_channels, cfg)

    def forward(self, points: torch.Tensor, batch_size: int):
        bev = self.encoder(points, batch_size).contiguous(memory_format=torch.channels_last)
        return self.heads(self.backbone(bev))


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
    the many cells around a moving car that are outside `warp_radius` yet above BASE_HEAT, and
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


def build_model(cfg: Config) -> Detector:
    if cfg.method not in (Method.DETECTOR, Method.FUTUREDET, Method.FAF):
        raise ValueError(cfg.method)
    return Detector(cfg)


__all__ = ["Detector", "build_model", "detection_loss", "focal_loss", "forward_splat",
           "regression_loss", "warp_loss"]
