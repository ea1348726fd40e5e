"""The voxel encoder (`model.encoder=voxel`): voxel assignment hand cases (borders, the z range,
empty voxels, the batch offset), voxel means, shapes against the pillar encoder, the shared
lag-bin channels, gradients, the config bounds, and the Detector built on it."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from futuredet.config import Encoder, GridConfig, Method, ModelConfig, apply_overrides, make_config
from futuredet.model import build_model
from futuredet.pillars import PillarEncoder
from futuredet.voxels import VoxelEncoder, num_z_bins, voxel_ids, voxel_means
from pipeline.errors import FdInputError

# 2 × 2 BEV cells of 1 m over x, y ∈ [−1, 1), 4 height bins of 1 m over z ∈ [−2, 2)
GRID = GridConfig(x_min_m=-1.0, x_max_m=1.0, y_min_m=-1.0, y_max_m=1.0, z_min_m=-2.0,
                  z_max_m=2.0, pillar_m=1.0)


def _pts(rows):
    """rows of (batch, x, y, z) → (N, 6) points with intensity 10·row and lag 0.05·row."""
    return torch.tensor([[b, x, y, z, 10.0 * i, 0.05 * i] for i, (b, x, y, z) in enumerate(rows)],
                        dtype=torch.float32)


def test_voxel_ids_borders_z_range_and_batch():
    pts = _pts([(0, -1.0, -1.0, -2.0),   # lower corner of everything: voxel (0, 0, 0)
                (0, 0.0, -0.5, 0.0),     # x on the cell border → ix 1; z 0 → iz 2
                (0, 0.5, 0.0, 1.999),    # y on the border → iy 1; z just below z_max → iz 3
                (0, 0.5, 0.5, 2.0),      # z = z_max: excluded
                (0, 0.5, 0.5, -2.001),   # below z_min: excluded
                (0, 1.0, 0.0, 0.0),      # x = x_max: excluded
                (1, -0.5, 0.5, -1.0)])   # batch 1: iz 1, iy 1, ix 0
    keep, cell, voxel = voxel_ids(pts, GRID, 1.0)
    assert keep.tolist() == [True, True, True, False, False, False, True]
    # cell = (b·ny + iy)·nx + ix; voxel = ((b·nz + iz)·ny + iy)·nx + ix, ny = nx = 2, nz = 4
    assert cell.tolist() == [0, 1, 3, 4 + 2]
    assert voxel.tolist() == [0, (2 * 2 + 0) * 2 + 1, (3 * 2 + 1) * 2 + 1,
                              ((1 * 4 + 1) * 2 + 1) * 2 + 0]
    assert num_z_bins(GRID, 1.0) == 4 and num_z_bins(GRID, 2.0) == 2


def test_voxel_means_are_per_voxel_and_empty_voxels_zero():
    pts = _pts([(0, 0.2, 0.2, 0.5), (0, 0.4, 0.8, 0.9), (0, -0.5, -0.5, -1.5)])
    keep, _, voxel = voxel_ids(pts, GRID, 1.0)
    assert voxel.tolist() == [(2 * 2 + 1) * 2 + 1] * 2 + [(0 * 2 + 0) * 2 + 0]
    mean = voxel_means(pts[keep], voxel, 1 * 4 * 2 * 2).view(1, 4, 2, 2, 5)
    # points 0 and 1 share voxel (iz 2, iy 1, ix 1): mean of x, y, z, intensity, lag
    assert mean[0, 2, 1, 1].tolist() == pytest.approx([0.3, 0.5, 0.7, 5.0, 0.025])
    assert mean[0, 0, 0, 0].tolist() == pytest.approx([-0.5, -0.5, -1.5, 20.0, 0.1])
    occupied = torch.zeros(1, 4, 2, 2, dtype=torch.bool)
    occupied[0, 2, 1, 1] = occupied[0, 0, 0, 0] = True
    assert (mean[~occupied] == 0).all() and len(mean[~occupied]) == 14


def _model_cfg(**kw) -> ModelConfig:
    return replace(ModelConfig(), pfn_channels=(8,), time_bins=3, corr_step=1, corr_radius=1,
                   time_min_z_m=-1.0, voxel_channels=(4, 6), **kw)


def test_shapes_lag_channels_and_gradient_match_the_pillar_encoder():
    grid = GridConfig(x_min_m=-4.0, x_max_m=4.0, y_min_m=-2.0, y_max_m=2.0, z_min_m=-2.0,
                      z_max_m=2.0, pillar_m=0.5)  # nx 16, ny 8, nz 4
    m = _model_cfg()
    torch.manual_seed(0)
    n = 400
    pts = torch.cat([torch.randint(0, 2, (n, 1)).float(),
                     torch.rand(n, 1) * 8 - 4, torch.rand(n, 1) * 4 - 2, torch.rand(n, 1) * 4 - 2,
                     torch.rand(n, 1), torch.randint(0, 4, (n, 1)) * 0.05], 1)
    vox = VoxelEncoder(grid, m)
    pil = PillarEncoder(grid, m.pfn_channels, m.time_bins, m.time_bin_s, m.corr_step,
                        m.corr_radius, m.time_min_z_m)
    # 8 learned + 3 lag bins + (2·1/1 + 1)² = 9 correlation channels, as the pillars
    assert vox.out_channels == pil.out_channels == 8 + 3 + 9
    assert vox.nz == 4 and vox.to_bev[0].in_channels == 6 * 1  # 4 → 2 → 1 height bins
    out, ref = vox(pts, 2), pil(pts, 2)
    assert out.shape == ref.shape == (2, 20, 8, 16)
    assert torch.equal(out[:, 8:], ref[:, 8:])  # identical lag-bin and correlation channels
    assert (out[:, 8:11] > 0).any()
    out[:, :8].square().sum().backward()
    for p in (vox.blocks[0][0].weight, vox.blocks[1][0].weight, vox.to_bev[0].weight):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_odd_height_bins_and_no_points():
    grid = replace(GRID, z_min_m=-3.0, z_max_m=2.0)  # 5 bins → 3 → 2 with two blocks
    m = replace(_model_cfg(), time_bins=0, corr_step=0)
    vox = VoxelEncoder(grid, m)
    assert vox.to_bev[0].in_channels == 6 * 2 and vox.out_channels == 8
    vox.eval()
    out = vox(torch.zeros((0, 6)), 3)
    assert out.shape == (3, 8, 2, 2) and torch.isfinite(out).all()


def test_voxel_config_bounds_and_detector():
    with pytest.raises(FdInputError, match="model.voxel_z_m must divide"):
        apply_overrides(make_config(), ["model.encoder=voxel", "voxel_z_m=3"])  # 8 m / 3 m
    with pytest.raises(FdInputError, match="model.voxel_z_m must divide"):
        apply_overrides(make_config(), ["voxel_z_m=0"])
    with pytest.raises(FdInputError, match="model.voxel_z_m must divide"):
        apply_overrides(make_config(), ["voxel_channels=8,0"])
    with pytest.raises(FdInputError, match=r"cannot parse 'sparse' as Encoder \(choices: "
                       r"pillars, voxel\)"):
        apply_overrides(make_config(), ["model.encoder=sparse"])
    small = ["x_min_m=-6.4", "x_max_m=6.4", "y_min_m=-6.4", "y_max_m=6.4", "pillar_m=0.4",
             "pfn_channels=8", "layer_nums=1", "layer_strides=2", "layer_channels=8",
             "up_channels=8", "head_channels=8", "head_conv_channels=8"]
    outs = {}
    for enc in ("pillars", "voxel"):
        cfg = apply_overrides(make_config(Method.FUTUREDET), [*small, f"model.encoder={enc}"])
        assert cfg.model.encoder is Encoder(enc)
        model = build_model(cfg)
        assert isinstance(model.encoder, VoxelEncoder if enc == "voxel" else PillarEncoder)
        pts = torch.tensor([[0, 1.0, 2.0, -1.0, 0.5, 0.0], [1, -3.0, 0.5, 0.0, 0.2, 0.1]])
        outs[enc] = [o.shape for o in model(pts, 2)]
    assert outs["voxel"] == outs["pillars"]  # same backbone and heads behind either encoder


@pytest.mark.slow
def test_cli_trains_and_infers_a_voxel_run(tmp_path):
    """`fd train --set model.encoder=voxel` (2 steps) records the encoder; `fd infer` loads it."""
    from toyworld import make_toy_workspace
    from typer.testing import CliRunner

    from fd.cli import app
    from futuredet.infer import load_run

    toy = make_toy_workspace(tmp_path / "toy", frames=4, nsweeps=2, cars=3, pedestrians=1,
                             extent_m=8, car_speed_max_mps=2.0)
    small = ["x_min_m=-12.8", "x_max_m=12.8", "y_min_m=-12.8", "y_max_m=12.8", "pillar_m=0.4",
             "pfn_channels=16", "layer_nums=1,1", "layer_strides=1,2", "layer_channels=16,32",
             "up_channels=32,32", "out_stride=1", "head_channels=32", "head_conv_channels=16",
             "num_workers=0", "validate=false", "model.encoder=voxel", "voxel_z_m=2",
             "voxel_channels=8,8"]
    run = tmp_path / "run"
    args = ["train", "--data", str(toy), "--out", str(run), "--config", "futuredet",
            "--max-steps", "2", *[a for s in small for a in ("--set", s)]]
    runner = CliRunner()
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    cfg, model = load_run(run)
    assert cfg.model.encoder is Encoder.VOXEL and isinstance(model.encoder, VoxelEncoder)
    assert model.encoder.nz == 4 and model.encoder.to_bev[0].in_channels == 8 * 1
    res = runner.invoke(app, ["infer", "--run", str(run), "--data", str(toy), "--split", "train",
                              "--out", str(tmp_path / "p.parquet")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "p.parquet").exists()
