"""PointPillars encoder in plain torch: points → pillar ids → PointNet → max-scatter → BEV canvas.

No per-pillar point cap and no compiled ops: a point's pillar is its flat (batch, y, x) canvas
cell; per-pillar means and maxima are `index_add_` / `scatter_reduce(amax)` straight onto the
dense canvas (empty cells → 0), so no sort or unique is needed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from futuredet.config import GridConfig

POINT_FEATURES = 5  # x, y, z, intensity, lag
DECORATED = POINT_FEATURES + 3 + 2  # + offset to pillar mean (3) + offset to pillar centre (2)


def pillar_ids(points: torch.Tensor, grid: GridConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Assign points to pillars.

    points: (N, 6) float with columns batch index, x, y, z, intensity, lag.
    Returns (keep (N,) bool: inside the grid; cell (N_kept,) int64 flat canvas index
    b·ny·nx + iy·nx + ix of each kept point)."""
    x, y, z = points[:, 1], points[:, 2], points[:, 3]
    ix = torch.floor((x - grid.x_min_m) / grid.pillar_m).long()
    iy = torch.floor((y - grid.y_min_m) / grid.pillar_m).long()
    keep = ((ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
            & (z >= grid.z_min_m) & (z < grid.z_max_m))
    b = points[keep, 0].long()
    return keep, (b * grid.ny + iy[keep]) * grid.nx + ix[keep]


class _ScatterMax(torch.autograd.Function):
    """Per-segment max whose backward is a gather (every point equal to its segment's max gets
    the segment's gradient), cheaper than scatter_reduce's own backward on CPU."""

    @staticmethod
    def forward(ctx, values, index, n):
        out = values.new_full((n, values.shape[1]), float("-inf"))
        out = out.scatter_reduce(0, index[:, None].expand_as(values), values, "amax",
                                 include_self=False)
        ctx.save_for_backward(values, index, out)
        return out

    @staticmethod
    def backward(ctx, grad):
        values, index, out = ctx.saved_tensors
        # index_select and where: faster on CPU than advanced indexing times a float mask
        return (torch.where(values == out.index_select(0, index), grad.index_select(0, index),
                            0.0), None, None)


def scatter_max(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """(N, C) values, (N,) segment index in [0, n) → (n, C) per-segment max (−inf if empty)."""
    return _ScatterMax.apply(values, index, n)


def scatter_mean(values: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    out = values.new_zeros((n, values.shape[1])).index_add_(0, index, values)
    count = torch.bincount(index, minlength=n).clamp(min=1).to(values.dtype)
    return out / count[:, None]


def decorate(points: torch.Tensor, cell: torch.Tensor, n_cells: int,
             grid: GridConfig) -> torch.Tensor:
    """(N_kept, 6) points → (N_kept, 10) features: x, y, z, intensity, lag, offsets to the
    pillar's point mean (3) and to the pillar's geometric centre (2)."""
    xyz = points[:, 1:4]
    mean = scatter_mean(xyz, cell, n_cells)[cell]
    ix = (cell % grid.nx).to(xyz.dtype)
    iy = ((cell // grid.nx) % grid.ny).to(xyz.dtype)
    cx = grid.x_min_m + (ix + 0.5) * grid.pillar_m
    cy = grid.y_min_m + (iy + 0.5) * grid.pillar_m
    centre = torch.stack([xyz[:, 0] - cx, xyz[:, 1] - cy], 1)
    return torch.cat([points[:, 1:6], xyz - mean, centre], 1)


class PFNLayer(nn.Module):
    """Linear + BN + ReLU per point, then max over the pillar; all but the last layer
    concatenate the pillar max back onto each point (PointPillars)."""

    def __init__(self, cin: int, cout: int, last: bool):
        super().__init__()
        self.last = last
        width = cout if last else cout // 2
        self.linear = nn.Linear(cin, width, bias=False)
        self.norm = nn.BatchNorm1d(width, eps=1e-3, momentum=0.1)

    def forward(self, feats: torch.Tensor, inverse: torch.Tensor, n: int) -> torch.Tensor:
        x = self.norm(self.linear(feats))
        if self.last:
            # max(relu(x)) = relu(max(x)), gradients included (ReLU is monotone): the ReLU
            # runs over the n cells instead of the N points
            return torch.relu(scatter_max(x, inverse, n))
        x = torch.relu(x)
        return torch.cat([x, scatter_max(x, inverse, n).index_select(0, inverse)], 1)


def time_bin(lag_s: torch.Tensor, bin_s: float, bins: int) -> torch.Tensor:
    """(N,) point lags (s) → (N,) int64 time bins in [0, bins): bin k holds lags near
    [k·bin_s − bin_s/4, (k+1)·bin_s − bin_s/4) (at 20 Hz and bin_s = 0.1: the keyframe with
    the next sweep, then pairs of sweeps); lags beyond the last bin go to the last."""
    return torch.floor(lag_s / bin_s + 0.25).long().clamp(0, bins - 1)


def lag_counts(points: torch.Tensor, cell: torch.Tensor, n: int, bins: int, bin_s: float,
               min_z_m: float) -> torch.Tensor:
    """(N, 6) points inside the grid and their (N,) flat cell in [0, n) → (n, bins) float32
    log(1 + number of points above `min_z_m`) per cell and lag bin (`time_bin`)."""
    above = points[:, 3] >= min_z_m  # ground returns look alike at every lag
    tb = time_bin(points[above, 5].float(), bin_s, bins)
    counts = torch.bincount(cell[above] * bins + tb, minlength=n * bins)
    return torch.log1p(counts.view(n, bins).float())


def motion_correlation(counts: torch.Tensor, step: int, radius: int) -> torch.Tensor:
    """Correlation of the newest and the oldest time bin over a grid of BEV shifts.

    counts: (B, T, H, W) log point counts per time bin (bin 0 newest). Both bins are dilated
    by a 3 × 3 max-pool; channel (i, j) is new(p) · old(p − d) with d = (j·step − radius,
    i·step − radius) pillars, so an object that moved by d between the two bins lights up
    channel d at its current cells (FlowNet's correlation, fixed, no weights). Returns
    (B, (2·radius/step + 1)², H, W)."""
    new = F.max_pool2d(counts[:, :1], 3, stride=1, padding=1)
    old = F.max_pool2d(counts[:, -1:], 3, stride=1, padding=1)
    old = F.pad(old, (radius, radius, radius, radius))
    h, w = counts.shape[-2:]
    shifts = range(-radius, radius + 1, step)
    out = [new * old[:, :, radius - dy:radius - dy + h, radius - dx:radius - dx + w]
           for dy in shifts for dx in shifts]
    return torch.cat(out, 1)


class PillarEncoder(nn.Module):
    """(N, 6) points of a batch → (B, C, ny, nx) BEV pseudo-image (rows = y, columns = x).

    With `time_bins` > 0 the canvas gets `time_bins` more channels: log(1 + number of points)
    of each pillar per time bin of the point lag. The PointNet max-pools the lag away inside
    a pillar; these channels keep where the object was at each sweep time side by side, so the
    convolutions can read motion as a spatial offset between channels (FaF's early fusion)."""

    def __init__(self, grid: GridConfig, channels: tuple[int, ...], time_bins: int = 0,
                 time_bin_s: float = 0.1, corr_step: int = 0, corr_radius: int = 0,
                 time_min_z_m: float = float("-inf")):
        super().__init__()
        self.grid = grid
        self.time_bins, self.time_bin_s = time_bins, time_bin_s
        self.corr_step, self.corr_radius = corr_step, corr_radius
        self.time_min_z_m = time_min_z_m
        n_corr = (2 * corr_radius // corr_step + 1) ** 2 if corr_step > 0 and time_bins > 1 else 0
        layers, cin = [], DECORATED
        for i, c in enumerate(channels):
            last = i == len(channels) - 1
            layers.append(PFNLayer(cin, c, last))
            cin = c
        self.layers = nn.ModuleList(layers)
        self.out_channels = channels[-1] + time_bins + n_corr
        self.n_corr = n_corr

    def forward(self, points: torch.Tensor, batch_size: int) -> torch.Tensor:
        g = self.grid
        n = batch_size * g.ny * g.nx
        keep, cell = pillar_ids(points, g)
        kept = points[keep]
        # the encoder runs in fp32: per-point BN on ~10⁵ points is slower in bf16 on CPU
        with torch.autocast(points.device.type, enabled=False):
            x = decorate(kept.float(), cell, n, g)
            for layer in self.layers:
                x = layer(x, cell, n)
        # empty cells: the last layer's ReLU of the max's −inf, 0
        return self.canvas(x, kept, cell, batch_size)

    def canvas(self, pooled: torch.Tensor, points: torch.Tensor, cell: torch.Tensor,
               batch_size: int) -> torch.Tensor:
        """Per-cell PointNet features (B·ny·nx, C), the (N, 6) points in the grid and their
        (N,) cells → the (B, out_channels, ny, nx) canvas: with the lag-bin counts and the
        motion correlation when configured."""
        g = self.grid
        canvas = pooled
        if self.time_bins > 0:
            counts = lag_counts(points, cell, len(pooled), self.time_bins, self.time_bin_s,
                                self.time_min_z_m)
            canvas = torch.cat([canvas, counts.to(pooled.dtype)], 1)
        canvas = canvas.view(batch_size, g.ny, g.nx, -1).permute(0, 3, 1, 2)
        if self.n_corr:
            bins = canvas[:, canvas.shape[1] - self.time_bins:]
            canvas = torch.cat([canvas, motion_correlation(bins, self.corr_step,
                                                           self.corr_radius)], 1)
        return canvas
