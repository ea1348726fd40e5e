"""The warp operators of FutureDet's warped recurrence (`model.warp_modes` > 0).

Between steps i−1 and i every cell predicts M displacement modes (codes in vel_scale_mps ·
step_dt_s units, and a mode logit); the recurrent features are forward-splatted along them,
and each destination carries on the displacement and objectness of what arrived (the next
step's constant-velocity base). Shapes: B batch, M modes, F features, H × W output cells.
"""

from __future__ import annotations

import torch

from futuredet.config import WarpCarry
from futuredet.targets import VEL

# cells whose step-0 heat is below this keep a zero constant-velocity base in the warp
BASE_HEAT = 0.05
# cells whose strongest arrival has less objectness than this carry no displacement on
CARRY_MIN_OBJECTNESS = 1e-2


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


def warp_step(prev: torch.Tensor, flow: torch.Tensor, objectness: torch.Tensor, *,
              max_code: float, code_to_cells: float, carry: WarpCarry,
              memory_format: torch.memory_format = torch.contiguous_format,
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One warped step: recurrent features prev (B, F, H, W), flow (B, M, 3, H, W) (the
    displacement codes and mode logit of each mode), objectness (B, H, W) of the cells.
    Codes are clamped to ±max_code and are code_to_cells cells per unit. Returns the moved
    features (B, F + 3, H, W) — splatted features, the objectness and the carried
    displacement code at each destination, in `memory_format` — that objectness (B, H, W)
    and the carried code (B, 2, H, W), detached: the next step's constant-velocity base."""
    m = flow.shape[1]
    code = flow[:, :, :2].clamp(-max_code, max_code)
    prob = torch.softmax(flow[:, :, 2], 1)  # (B, M, H, W)
    cells = code * code_to_cells
    src = prev.float()[:, None].expand(-1, m, -1, -1, -1)  # every mode carries the features
    if carry is WarpCarry.STRONGEST:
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
    out = moved.to(prev.dtype).contiguous(memory_format=memory_format)
    return out, objectness, arrived.detach()
