"""Voxel encoder in plain torch (VoxelNet / SECOND style, dense): points → voxels → mean of
their points → Conv3d stack that halves the height → height folded into channels → BEV canvas.

Voxels share the BEV cells of the pillar grid (`grid.pillar_m`) and split z_min … z_max into
`model.voxel_z_m` bins. A point's voxel is its flat (batch, z, y, x) index on the dense grid;
the per-voxel mean of x, y, z, intensity and lag (the reference VoxelFeatureExtractor) is one
`index_add_` onto that grid (empty voxels → 0), so no sort, unique or per-voxel loop is needed.
The same lag-bin counts and motion-correlation channels as `futuredet.pillars.PillarEncoder`
are appended, so the two encoders differ only in the learned part.
"""

from __future__ import annotations

import torch
from torch import nn

from futuredet.config import GridConfig, ModelConfig
from futuredet.pillars import POINT_FEATURES, lag_counts, motion_correlation, pillar_ids


def num_z_bins(grid: GridConfig, voxel_z_m: float) -> int:
    return round((grid.z_max_m - grid.z_min_m) / voxel_z_m)


def voxel_ids(points: torch.Tensor, grid: GridConfig,
              voxel_z_m: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Assign points to voxels.

    points: (N, 6) float, columns batch index, x, y, z, intensity, lag. Returns (keep (N,)
    bool: inside the grid, z_min ≤ z < z_max; cell (N_kept,) int64 flat BEV index
    b·ny·nx + iy·nx + ix as `pillar_ids`; voxel (N_kept,) int64 flat index
    ((b·nz + iz)·ny + iy)·nx + ix on the dense (B, nz, ny, nx) grid)."""
    keep, cell = pillar_ids(points, grid)
    nz, plane = num_z_bins(grid, voxel_z_m), grid.ny * grid.nx
    # clamp: z just below z_max can round up to bin nz in float32
    iz = torch.floor((points[keep, 3] - grid.z_min_m) / voxel_z_m).long().clamp(0, nz - 1)
    b, yx = cell // plane, cell % plane
    return keep, cell, (b * nz + iz) * plane + yx


def voxel_means(points: torch.Tensor, voxel: torch.Tensor, n_voxels: int) -> torch.Tensor:
    """(N, 6) kept points and their (N,) voxel → (n_voxels, 5) mean x, y, z, intensity, lag
    of each voxel's points (0 for an empty voxel)."""
    feats = points[:, 1:1 + POINT_FEATURES].float()
    total = feats.new_zeros((n_voxels, POINT_FEATURES)).index_add_(0, voxel, feats)
    count = torch.bincount(voxel, minlength=n_voxels).clamp(min=1).to(feats.dtype)
    return total / count[:, None]


def _conv3d_bn(cin: int, cout: int) -> nn.Sequential:
    """3×3×3 conv, stride 2 in z (height halved, rounded up), 1 in y and x; BN; ReLU."""
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=(2, 1, 1), padding=1, bias=False),
                         nn.BatchNorm3d(cout, eps=1e-3, momentum=0.1), nn.ReLU(inplace=True))


class VoxelEncoder(nn.Module):
    """(N, 6) points of a batch → (B, C, ny, nx) BEV map, C = `out_channels` (rows = y).

    The voxel means (B, 5, nz, ny, nx) go through `voxel_channels` Conv3d blocks (each halving
    nz), the remaining height is folded into channels and a 1×1 conv maps them to
    `pfn_channels[-1]` (the pillar encoder's width), then the lag-bin counts
    (`time_bins`) and correlation channels (`corr_step`) follow as in `PillarEncoder`."""

    def __init__(self, grid: GridConfig, m: ModelConfig):
        super().__init__()
        self.grid, self.voxel_z_m = grid, m.voxel_z_m
        self.nz = num_z_bins(grid, m.voxel_z_m)
        self.time_bins, self.time_bin_s, self.time_min_z_m = m.time_bins, m.time_bin_s, \
            m.time_min_z_m
        self.corr_step, self.corr_radius = m.corr_step, m.corr_radius
        self.n_corr = (2 * m.corr_radius // m.corr_step + 1) ** 2 \
            if m.corr_step > 0 and m.time_bins > 1 else 0
        blocks, cin, nz = [], POINT_FEATURES, self.nz
        for c in m.voxel_channels:
            blocks.append(_conv3d_bn(cin, c))
            cin, nz = c, (nz + 1) // 2
        self.blocks = nn.Sequential(*blocks)
        width = m.pfn_channels[-1]
        self.to_bev = nn.Sequential(nn.Conv2d(cin * nz, width, 1, bias=False),
                                    nn.BatchNorm2d(width, eps=1e-3, momentum=0.1),
                                    nn.ReLU(inplace=True))
        self.out_channels = width + self.time_bins + self.n_corr

    def forward(self, points: torch.Tensor, batch_size: int) -> torch.Tensor:
        g = self.grid
        n_cells = batch_size * g.ny * g.nx
        keep, cell, voxel = voxel_ids(points, g, self.voxel_z_m)
        kept = points[keep]
        with torch.autocast(points.device.type, enabled=False):  # the scatter in fp32
            mean = voxel_means(kept, voxel, n_cells * self.nz)
        dense = mean.view(batch_size, self.nz, g.ny, g.nx, POINT_FEATURES).permute(0, 4, 1, 2, 3)
        x = self.blocks(dense.contiguous(memory_format=torch.channels_last_3d))
        bev = self.to_bev(x.flatten(1, 2))  # (B, C·nz', ny, nx), channel = c·nz' + z
        if self.time_bins <= 0:
            return bev
        counts = lag_counts(kept, cell, n_cells, self.time_bins, self.time_bin_s,
                            self.time_min_z_m)
        counts = counts.view(batch_size, g.ny, g.nx, -1).permute(0, 3, 1, 2).to(bev.dtype)
        out = [bev, counts]
        if self.n_corr:
            out.append(motion_correlation(counts, self.corr_step, self.corr_radius).to(bev.dtype))
        return torch.cat(out, 1)
