"""The network: PointPillars (or voxels, `model.encoder`) + BEV backbone/neck + CenterPoint
heads, one head set per step (t only for the detector and FaF*, t … t+6 for FutureDet).
Losses: `futuredet.losses`; the warped recurrence's operators: `futuredet.warp`.

Outputs: hm (B, S, C, H, W) heatmap logits, code (B, S, C, D, H, W) regression codes
(see `futuredet.targets`) and, with FutureDet's warped recurrence, flow (B, S−1, M, 3, H, W):
per step i−1 → i, M displacement modes (dx, dy in vel_scale_mps · step_dt_s units, mode
logit) at every cell, else None. S steps, C classes, H × W the output grid.
"""

from __future__ import annotations

import math
import os
import shutil
import warnings

import torch
from torch import nn

from futuredet.config import Config, Encoder, Method
from futuredet.maps import MAP_CHANNELS
from futuredet.pillars import PillarEncoder
from futuredet.targets import code_dim
from futuredet.voxels import VoxelEncoder
from futuredet.warp import constant_velocity_base, warp_step

# CenterPoint uses 0.01 for ~100k-step schedules; short CPU schedules need faster statistics
BN_MOMENTUM = 0.1


def _conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1,
             dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, padding=dilation * (k // 2),
                                   dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout, eps=1e-3, momentum=BN_MOMENTUM), nn.ReLU(inplace=True))


class _CatConvBN(nn.Sequential):
    """`_conv_bn` of cat([a, b], 1), computed as conv(a, W[:, :ca]) + conv(b, W[:, ca:]): the
    same function (and state-dict keys) without the concatenated copy, which cost ≈ 10 % of
    the recurrence's step convolutions (forward + backward) on a 2-core AVX2 CPU."""

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        conv, ca = self[0], a.shape[1]
        # the conv's own forward with a weight slice: its stride, padding and dilation apply
        y = (conv._conv_forward(a, conv.weight[:, :ca], None)
             + conv._conv_forward(b, conv.weight[:, ca:], None))
        return self[2](self[1](y))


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
        self.memory_format = torch.contiguous_format  # of the warped features (Detector sets it)
        if self.recurrent:
            for _ in range(1, self.num_steps):
                rc, d = m.recurrent_channels, m.recurrent_dilation
                # d > 1: a second, dilated conv widens the shift step i can make w.r.t. step
                # i−1 from ±1 to ±(1 + d) cells (a car at 10 m/s moves 6 cells per step)
                self.rec.append(_conv_bn(hc, rc) if d == 1 else
                                nn.Sequential(_conv_bn(hc, rc), _conv_bn(rc, rc, dilation=d)))
                extra = 3 if self.warp_modes else 0  # splatted objectness and displacement
                self.step_conv.append(_CatConvBN(*_conv_bn(hc + rc + extra, hc, m.step_kernel)))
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
                prev, objectness, carried_code = warp_step(
                    prev, fl, objectness, max_code=self.warp_max_code,
                    code_to_cells=self.code_to_cells, carry=self.warp_carry,
                    memory_format=self.memory_format)
            feats.append(self.step_conv[i](shared, prev))
        return feats, hms, codes, (torch.stack(flows, 1) if flows else None)

    def forward(self, x: torch.Tensor):
        """(B, cin, H, W) → hm (B, S, C, H, W), code (B, S, C, D, H, W), flow or None."""
        _, hms, codes, flow = self.run_steps(self.shared(x))
        return torch.stack(hms, 1), torch.stack(codes, 1), flow


class Detector(nn.Module):
    """(N, 6) batched points (batch index first) → (hm, code, flow) head outputs; with
    `model.map_channel`, the (B, 1, ny, nx) map raster is concatenated to the encoder's BEV."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        self.encoder = VoxelEncoder(cfg.grid, m) if m.encoder is Encoder.VOXEL else \
            PillarEncoder(cfg.grid, m.pfn_channels, m.time_bins, m.time_bin_s,
                          m.corr_step, m.corr_radius, m.time_min_z_m)
        self.map_channels = MAP_CHANNELS if m.map_channel else 0
        self.backbone = Backbone(self.encoder.out_channels + self.map_channels, cfg)
        self.heads = StepHeads(self.backbone.out_channels, cfg)
        self.set_memory_format(torch.contiguous_format)

    def set_memory_format(self, fmt: torch.memory_format) -> None:
        """Layout of the BEV feature maps (`futuredet.infer.memory_format`); the parameters
        follow with `.to(memory_format=fmt)`."""
        self.memory_format = self.heads.memory_format = fmt

    def forward(self, points: torch.Tensor, batch_size: int, map_bev: torch.Tensor | None = None):
        bev = self.encoder(points, batch_size)
        if self.map_channels:
            if map_bev is None:
                raise ValueError("model.map_channel is on: pass the batch's map raster")
            bev = torch.cat([bev, map_bev.to(bev.dtype)], 1)
        bev = bev.contiguous(memory_format=self.memory_format)
        return self.heads(self.backbone(bev))


def has_cxx_compiler() -> bool:
    """Whether inductor's CPU backend finds a C++ compiler ($CXX, g++, c++ or clang++)."""
    cxx = os.environ.get("CXX")
    return any(shutil.which(c) for c in ([cxx] if cxx else []) + ["g++", "c++", "clang++"])


def compile_dense(model: Detector) -> bool:
    """torch.compile, in place (state-dict keys unchanged), the parts of `model` with fixed
    shapes: the backbone and every head conv block (the encoder's point count and the warp's
    moving cells vary per batch). Returns False, with one warning, where no C++ compiler is
    found: the model then runs eager."""
    if not has_cxx_compiler():
        warnings.warn("train.compile: no C++ compiler found (inductor's CPU backend needs one); "
                      "training eager", stacklevel=2)
        return False
    import torch._inductor.config as inductor_config
    inductor_config.layout_optimization = False  # keep the model's memory format (see infer)
    h = model.heads
    for module in [model.backbone, h.shared, *h.heads, *h.rec, *h.step_conv]:
        module.compile()
    return True


def build_model(cfg: Config) -> Detector:
    if cfg.method not in (Method.DETECTOR, Method.FUTUREDET, Method.FAF):
        raise ValueError(cfg.method)
    return Detector(cfg)


__all__ = ["Backbone", "Detector", "StepHeads", "build_model", "compile_dense", "has_cxx_compiler"]
