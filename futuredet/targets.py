"""CenterPoint targets: box ↔ regression code at a heatmap cell, Gaussian heatmaps, decoding.

Regression code per object (D = 10, FaF* adds 2 × HORIZON_STEPS):
    [dx, dy] sub-cell offset of the centre, z (m), log w, log l, log h, sin yaw, cos yaw,
    v (2): step 0 velocity; FutureDet step i > 0: backcast velocity
           (centre at step i−1 minus centre at step i) / step_dt,
    FaF* traj (2 × 6): velocity from step k−1 to step k (displacement / step_dt), k = 1 … 6.
Velocities are coded in units of `target.vel_scale_mps`, so that, like the other entries,
they are O(1): Adam moves each weight by about the learning rate per step, and a head that
must output 10 (m/s) from unit features needs far more steps than a CPU schedule has.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from futuredet.config import Config, Method
from pipeline.schemas import HORIZON_STEPS

BASE_CODE = 10
VEL = slice(8, 10)
TRAJ = slice(10, 10 + 2 * HORIZON_STEPS)


def code_dim(cfg: Config) -> int:
    return BASE_CODE + (2 * HORIZON_STEPS if cfg.method is Method.FAF else 0)


def encode_boxes(boxes: np.ndarray, cfg: Config):
    """(M, 9) boxes in the keyframe LiDAR frame → (ix (M,), iy (M,), inside (M,), code (M, 10)).

    ix, iy are the integer output cells of the centres; inside says whether they lie on the
    grid. The velocity slot holds the boxes' own vx, vy (NaN stays NaN)."""
    g, cell = cfg.grid, cfg.out_cell_m
    h, w = cfg.out_shape
    u = (boxes[:, 0] - g.x_min_m) / cell
    v = (boxes[:, 1] - g.y_min_m) / cell
    ix, iy = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    code = np.stack([
        u - ix, v - iy, boxes[:, 2],
        np.log(np.maximum(boxes[:, 3], 1e-3)), np.log(np.maximum(boxes[:, 4], 1e-3)),
        np.log(np.maximum(boxes[:, 5], 1e-3)),
        np.sin(boxes[:, 6]), np.cos(boxes[:, 6]),
        boxes[:, 7] / cfg.target.vel_scale_mps, boxes[:, 8] / cfg.target.vel_scale_mps,
    ], -1)
    return ix, iy, inside, code


def decode_boxes(ix: torch.Tensor, iy: torch.Tensor, code: torch.Tensor, cfg: Config) -> torch.Tensor:
    """Inverse of `encode_boxes`: (M,) cells and (M, ≥10) codes → (M, 9) boxes (velocity in
    m/s)."""
    g, cell = cfg.grid, cfg.out_cell_m
    x = (ix.to(code.dtype) + code[:, 0]) * cell + g.x_min_m
    y = (iy.to(code.dtype) + code[:, 1]) * cell + g.y_min_m
    size = torch.exp(code[:, 3:6])
    yaw = torch.atan2(code[:, 6], code[:, 7])
    vel = code[:, VEL] * cfg.target.vel_scale_mps
    return torch.cat([x[:, None], y[:, None], code[:, 2:3], size, yaw[:, None], vel], 1)


def decode_displacements(code: np.ndarray, cfg: Config) -> np.ndarray:
    """FaF* codes (M, D) → (M, HORIZON_STEPS, 2) centre displacements step k−1 → k (m)."""
    scale = cfg.target.vel_scale_mps * cfg.data.step_dt_s
    return code[:, TRAJ].reshape(len(code), HORIZON_STEPS, 2) * scale


def gaussian_radius(length: np.ndarray, width: np.ndarray, min_overlap: float) -> np.ndarray:
    """CenterNet/CenterPoint radius (cells) so that a corner-shifted box keeps IoU ≥ min_overlap."""
    h, w, mo = np.asarray(length, float), np.asarray(width, float), min_overlap
    b1, c1 = h + w, w * h * (1 - mo) / (1 + mo)
    r1 = (b1 + np.sqrt(np.maximum(b1 ** 2 - 4 * c1, 0))) / 2
    b2, c2 = 2 * (h + w), (1 - mo) * w * h
    r2 = (b2 + np.sqrt(np.maximum(b2 ** 2 - 16 * c2, 0))) / 2
    a3, b3, c3 = 4 * mo, -2 * mo * (h + w), (mo - 1) * w * h
    r3 = (b3 + np.sqrt(np.maximum(b3 ** 2 - 4 * a3 * c3, 0))) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def draw_gaussians(heat: np.ndarray, channel: np.ndarray, ix: np.ndarray, iy: np.ndarray,
                   radius: np.ndarray) -> None:
    """Max-splat Gaussians of integer `radius` (σ = (2r+1)/6) at cells (ix, iy) of
    heat[channel] in place. heat: (C, H, W); the other arrays (M,)."""
    if len(ix) == 0:
        return
    _, hh, ww = heat.shape
    rmax = int(radius.max())
    off = np.arange(-rmax, rmax + 1)
    dy, dx = np.meshgrid(off, off, indexing="ij")  # (P, P)
    sigma = (2 * radius + 1) / 6.0
    g = np.exp(-(dx[None] ** 2 + dy[None] ** 2) / (2 * sigma[:, None, None] ** 2))
    xx, yy = ix[:, None, None] + dx[None], iy[:, None, None] + dy[None]
    ok = ((np.abs(dx)[None] <= radius[:, None, None]) & (np.abs(dy)[None] <= radius[:, None, None])
          & (xx >= 0) & (xx < ww) & (yy >= 0) & (yy < hh))
    ch = np.broadcast_to(channel[:, None, None], ok.shape)
    np.maximum.at(heat, (ch[ok], yy[ok], xx[ok]), g[ok].astype(heat.dtype))


def build_targets(boxes: np.ndarray, labels: np.ndarray, cfg: Config) -> dict[str, np.ndarray]:
    """Dense training targets of one frame.

    boxes: (M, NUM_STEPS, 9) in the (augmented) keyframe LiDAR frame, NaN where missing;
    labels: (M,) class indices. Returns, with S = cfg.num_steps, C classes, K = max_objects:
    hm (S, C, H, W) float32, ind (S, C, K) int64 (flat y·W + x), mask (S, C, K) float32,
    code (S, C, K, D) float32, weight (S, C, K, D) float32 (0 where a code entry is unknown).
    With `target.dense_vel_radius` r > 0 also vel_map (S, C, V, H, W) and vel_w (S, C, H, W):
    the V velocity-like code entries (`velocity_mask`) of the nearest object on every cell
    within r cells of its centre (weight 1 where they are all known), supervised densely
    instead of at the centre only.
    With FutureDet's warped recurrence (`model.warp_modes` > 0) also flow_map (S−1, 2, H, W)
    and flow_w (S−1, H, W): on the cells within `target.warp_radius` of each step-s centre
    the displacement of that object from step s to s+1 (units vel_scale_mps · step_dt_s),
    weight 1 where known (class-agnostic; nearest centre wins).
    """
    s_n, c_n, k_n, d = cfg.num_steps, len(cfg.data.classes), cfg.target.max_objects, code_dim(cfg)
    h, w = cfg.out_shape
    hm = np.zeros((s_n, c_n, h, w), np.float32)
    ind = np.zeros((s_n, c_n, k_n), np.int64)
    mask = np.zeros((s_n, c_n, k_n), np.float32)
    code = np.zeros((s_n, c_n, k_n, d), np.float32)
    weight = np.zeros((s_n, c_n, k_n, d), np.float32)
    cell = cfg.out_cell_m
    dt = cfg.data.step_dt_s
    speed0 = np.hypot(boxes[:, 0, 7], boxes[:, 0, 8]) if len(boxes) else np.zeros(0)
    speed0 = np.nan_to_num(speed0)
    r_d, vs = cfg.target.dense_vel_radius, cfg.target.vel_scale_mps
    vmask = velocity_mask(cfg).numpy()
    if r_d > 0:
        vel_map = np.zeros((s_n, c_n, int(vmask.sum()), h, w), np.float32)
        vel_w = np.zeros((s_n, c_n, h, w), np.float32)
    warp = cfg.method is Method.FUTUREDET and cfg.model.warp_modes > 0 and s_n > 1
    if warp:
        flow_map = np.zeros((s_n - 1, 1, 2, h, w), np.float32)
        flow_w = np.zeros((s_n - 1, 1, h, w), np.float32)
    for s in range(s_n):
        b = boxes[:, s]
        valid = np.isfinite(b[:, 0])
        ix, iy, inside, c = encode_boxes(np.nan_to_num(b, nan=0.0), cfg)
        c[:, VEL] = b[:, 7:9] / vs  # NaN kept where the velocity is unknown
        if cfg.method is Method.FUTUREDET and s > 0:
            c[:, VEL] = (boxes[:, s - 1, 0:2] - b[:, 0:2]) / (dt * vs)
        extra = np.zeros((len(b), d - BASE_CODE))
        if cfg.method is Method.FAF:
            extra = ((boxes[:, 1:, 0:2] - boxes[:, :-1, 0:2]) / (dt * vs)).reshape(len(b), -1)
        full = np.concatenate([c, extra], 1)
        ok = valid & inside
        radius = gaussian_radius(b[:, 4] / cell, b[:, 3] / cell, cfg.target.min_overlap)
        radius = np.nan_to_num(radius)
        if cfg.method is Method.FUTUREDET and cfg.target.speed_radius:
            radius = radius * np.minimum(np.maximum(1.0, speed0 * (s + 1) / 2.0), 4.0)
        radius = np.maximum(cfg.target.min_radius, radius.astype(np.int64))
        draw_gaussians(hm[s], labels[ok], ix[ok], iy[ok], radius[ok])
        if r_d > 0:
            _draw_dense_velocity(vel_map[s], vel_w[s], b, full[:, vmask], labels, ok, r_d, cfg)
        if warp and s < s_n - 1:
            disp = (boxes[:, s + 1, 0:2] - b[:, 0:2]) / (dt * vs)  # NaN where s+1 is unknown
            _draw_dense_velocity(flow_map[s], flow_w[s], b, disp, np.zeros_like(labels), ok,
                                 cfg.target.warp_radius, cfg)
        for ci in range(c_n):
            sel = np.flatnonzero(ok & (labels == ci))[:k_n]
            m = len(sel)
            ind[s, ci, :m] = iy[sel] * w + ix[sel]
            mask[s, ci, :m] = 1.0
            fin = np.isfinite(full[sel])
            code[s, ci, :m] = np.where(fin, full[sel], 0.0)
            weight[s, ci, :m] = fin
    out = {"hm": hm, "ind": ind, "mask": mask, "code": code, "weight": weight}
    if r_d > 0:
        out.update(vel_map=vel_map, vel_w=vel_w)
    if warp:
        out.update(flow_map=flow_map[:, 0], flow_w=flow_w[:, 0])
    return out


def _draw_dense_velocity(vel_map: np.ndarray, vel_w: np.ndarray, boxes: np.ndarray,
                         vel_code: np.ndarray, labels: np.ndarray, ok: np.ndarray, r: int,
                         cfg: Config) -> None:
    """Write each object's velocity codes on the cells within `r` cells of its centre
    (nearest centre wins). vel_map (C, V, H, W), vel_w (C, H, W) in place; boxes (M, 9),
    vel_code (M, V), labels (M,), ok (M,) bool (present and on the grid)."""
    g, cell = cfg.grid, cfg.out_cell_m
    _, _, h, w = vel_map.shape
    sel = np.flatnonzero(ok)
    if len(sel) == 0:
        return
    u = (boxes[sel, 0] - g.x_min_m) / cell  # centre in cell units
    v = (boxes[sel, 1] - g.y_min_m) / cell
    off = np.arange(-r, r + 1)
    dy, dx = np.meshgrid(off, off, indexing="ij")
    xx = np.floor(u).astype(np.int64)[:, None, None] + dx[None]
    yy = np.floor(v).astype(np.int64)[:, None, None] + dy[None]
    dist = np.hypot(xx + 0.5 - u[:, None, None], yy + 0.5 - v[:, None, None])
    lab = np.broadcast_to(labels[sel][:, None, None], xx.shape)
    obj = np.broadcast_to(np.arange(len(sel))[:, None, None], xx.shape)
    on = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
    flat = (lab[on] * h + yy[on]) * w + xx[on]
    d, o = dist[on], obj[on]
    best = np.full(vel_w.size, np.inf)
    np.minimum.at(best, flat, d)
    win = d == best[flat]  # nearest centre per cell (ties: any of them)
    flat, o = flat[win], o[win]
    vc = vel_code[sel][o]
    known = np.isfinite(vc).all(1)
    c_i, rest = np.divmod(flat, h * w)
    y_i, x_i = np.divmod(rest, w)
    vel_map[c_i, :, y_i, x_i] = np.where(known[:, None], vc, 0.0)
    vel_w[c_i, y_i, x_i] = known


def velocity_mask(cfg: Config) -> torch.Tensor:
    """(D,) bool: the velocity-like code entries (velocity / backcast, FaF* steps)."""
    m = torch.zeros(code_dim(cfg), dtype=torch.bool)
    m[VEL] = True
    if cfg.method is Method.FAF:
        m[TRAJ] = True
    return m


def code_weights(cfg: Config) -> torch.Tensor:
    """(D,) per-entry L1 weights (CenterPoint: 1 for the box, 0.2 for velocities)."""
    wts = torch.ones(code_dim(cfg))
    wts[VEL] = cfg.target.vel_code_weight
    if cfg.method is Method.FAF:
        wts[TRAJ] = cfg.target.traj_code_weight
    return wts


def decode_step(hm_logits: torch.Tensor, code: torch.Tensor, cfg: Config,
                step: int = 0) -> list[dict]:
    """Peaks of one step's heads → boxes per frame.

    hm_logits: (B, C, H, W); code: (B, C, D, H, W). Returns per frame a dict with boxes
    (N, 9), scores (N,), labels (N,) int64, code (N, D) raw regression (for backcast / traj),
    float32, and cell (N,) int64, the flat index (row · W + column) of each peak; peaks above `decode.score_threshold` (step 0) or
    `decode.future_score_threshold` (steps ≥ 1), at most `max_per_class` per class."""
    dc = cfg.decode
    threshold = dc.score_threshold if step == 0 else dc.future_score_threshold
    b_n, c_n, h, w = hm_logits.shape
    heat = torch.sigmoid(hm_logits.float())
    k = dc.nms_kernel
    peak = F.max_pool2d(heat, k, stride=1, padding=k // 2) == heat
    heat = heat * peak
    top = min(dc.max_per_class, h * w)
    scores, idx = heat.reshape(b_n, c_n, -1).topk(top, dim=-1)  # (B, C, top)
    d = code.shape[2]
    flat = code.float().reshape(b_n, c_n, d, h * w)
    picked = torch.gather(flat, 3, idx[:, :, None, :].expand(-1, -1, d, -1))  # (B, C, D, top)
    picked = picked.permute(0, 1, 3, 2)  # (B, C, top, D)
    out = []
    labels_all = torch.arange(c_n)[:, None].expand(c_n, top)
    for bi in range(b_n):
        keep = scores[bi] > threshold  # (C, top)
        ii = idx[bi][keep]
        cd = picked[bi][keep]
        boxes = decode_boxes(ii % w, ii // w, cd, cfg)
        out.append({"boxes": boxes, "scores": scores[bi][keep], "labels": labels_all[keep],
                    "code": cd, "cell": ii})
    return out
