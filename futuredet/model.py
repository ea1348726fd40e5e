"""PointPillars + BEV backbone/neck + CenterPoint heads, one head set per step (t only for the
detector and FaF*, t … t+6 for FutureDet), with the losses.

Outputs: hm (B, S, C, H, W) heatmap logits and code (B, S, C, D, H, W) regression codes
(see `futuredet.targets`), S steps, C classes, H × W the output grid.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from futuredet.config import Config, Method
from futuredet.pillars import PillarEncoder
from futuredet.targets import code_dim, code_weights, velocity_mask

# CenterPoint uses 0.01 for ~100k-step schedules; short CPU schedules need faster statistics
BN_MOMENTUM = 0.1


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


class StepHeads(nn.Module):
    """Shared conv, then per step a feature map and per class a heatmap + code head.

    With `model.recurrent` (FutureDet), step i > 0's features are a conv of the shared features
    concatenated with a shallow conv block applied to step i−1's features."""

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
        if self.recurrent:
            for _ in range(1, self.num_steps):
                rc, d = m.recurrent_channels, m.recurrent_dilation
                # d > 1: a second, dilated conv widens the shift step i can make w.r.t. step
                # i−1 from ±1 to ±(1 + d) cells (a car at 10 m/s moves 6 cells per step)
                self.rec.append(_conv_bn(hc, rc) if d == 1 else
                                nn.Sequential(_conv_bn(hc, rc), _conv_bn(rc, rc, dilation=d)))
                self.step_conv.append(_conv_bn(hc + m.recurrent_channels, hc))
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

    def step_features(self, shared: torch.Tensor) -> list[torch.Tensor]:
        feats = [shared]
        for i in range(1, self.num_steps):
            if self.recurrent:
                prev = self.rec[i - 1](feats[-1])
                feats.append(self.step_conv[i - 1](torch.cat([shared, prev], 1)))
            else:
                feats.append(shared)
        return feats

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shared = self.shared(x)
        b, _, h, w = shared.shape
        hms, codes = [], []
        for head, f in zip(self.heads, self.step_features(shared)):
            o = head(f).view(b, self.num_classes, 1 + self.code_dim, h, w)
            hms.append(o[:, :, 0])
            codes.append(o[:, :, 1:])
        return torch.stack(hms, 1), torch.stack(codes, 1)


class Detector(nn.Module):
    """(N, 6) batched points (batch index first) → (hm, code) head outputs."""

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


def detection_loss(hm: torch.Tensor, code: torch.Tensor, batch: dict, cfg: Config):
    """Total loss (summed over classes, averaged over steps) and its parts (floats)."""
    hm_l = focal_loss(hm, batch["hm"], batch["ind"], batch["mask"])
    reg_l = regression_loss(code, batch, cfg)
    if "vel_map" in batch:
        reg_l = reg_l + dense_velocity_loss(code, batch, cfg)
    t = cfg.target
    total = (t.hm_weight * hm_l + t.loc_weight * reg_l).sum(1).mean()
    return total, {"loss": float(total.detach()), "hm_loss": float(hm_l.sum(1).mean().detach()),
                   "reg_loss": float(reg_l.sum(1).mean().detach())}


def build_model(cfg: Config) -> Detector:
    if cfg.method not in (Method.DETECTOR, Method.FUTUREDET, Method.FAF):
        raise ValueError(cfg.method)
    return Detector(cfg)


__all__ = ["Detector", "build_model", "detection_loss", "focal_loss", "regression_loss"]
