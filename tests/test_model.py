"""Unit tests of the learned-model building blocks: config, pillars, targets, augmentation,
losses, heads (fast; tiny grids)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from futuredet.augment import GlobalAug
from futuredet.config import (
    CONFIG_VERSION,
    Config,
    GridConfig,
    MemoryFormat,
    Method,
    Precision,
    Preset,
    WarpCarry,
    apply_overrides,
    config_from_json,
    config_to_json,
    make_config,
    migrate_config,
)
from futuredet.frames import transform_boxes
from futuredet.losses import (
    dense_velocity_loss,
    detection_loss,
    focal_loss,
    regression_loss,
    warp_loss,
)
from futuredet.model import Detector, StepHeads, _CatConvBN, _conv_bn
from futuredet.pillars import (
    PillarEncoder,
    motion_correlation,
    pillar_ids,
    scatter_max,
    scatter_mean,
    time_bin,
)
from futuredet.targets import (
    BASE_CODE,
    build_targets,
    code_dim,
    decode_boxes,
    decode_displacements,
    decode_step,
    encode_boxes,
    gaussian_radius,
)
from futuredet.warp import forward_splat, strongest_arrival, warp_step
from pipeline import settings as pipeline_settings
from pipeline.errors import FdInputError
from pipeline.geometry import invert_rigid
from pipeline.io import to_jsonable
from pipeline.schemas import NUM_STEPS, ObjectClass

V0_CONFIG = Path(__file__).parent / "data" / "futuredet_config_v0.json"
TINY = ["x_min_m=-6.4", "x_max_m=6.4", "y_min_m=-6.4", "y_max_m=6.4", "pillar_m=0.2",
        "pfn_channels=8", "layer_nums=0,1", "layer_strides=2,2", "layer_channels=8,16",
        "up_channels=8,8", "out_stride=2", "head_channels=8", "head_conv_channels=8",
        "recurrent_channels=4"]


def tiny(method: Method = Method.DETECTOR, *extra: str) -> Config:
    return apply_overrides(make_config(method), [*TINY, *extra])


# --- config ---------------------------------------------------------------------------------

def test_presets_and_grid():
    cpu, nus = make_config(), make_config(Method.DETECTOR, Preset.NUSCENES)
    assert (cpu.grid.nx, cpu.grid.ny, cpu.out_shape) == (256, 256, (128, 128))
    assert (nus.grid.nx, nus.out_shape) == (512, (128, 128))
    assert make_config(Method.FUTUREDET).num_steps == NUM_STEPS
    assert make_config(Method.FAF).num_steps == 1


def test_overrides_are_typed():
    cfg = apply_overrides(make_config(), ["train.lr_max=3e-4", "nsweeps=3", "augment=false",
                                          "precision=bf16", "layer_channels=(16, 32, 64)",
                                          "classes=car", "rank=product"])
    assert cfg.train.lr_max == 3e-4 and isinstance(cfg.data.nsweeps, int)
    assert cfg.data.augment is False and cfg.train.precision is Precision.BF16
    assert cfg.model.layer_channels == (16, 32, 64)
    assert cfg.data.classes == (ObjectClass.CAR,)
    assert cfg.decode.rank.value == "product"
    with pytest.raises(FdInputError, match="time_bins ≥ 2"):
        apply_overrides(make_config(), ["time_bins=0", "corr_step=4"])
    for bad in ["nope=1", "lr_max=fast", "precision=fp8", "train.lr_max", "grid.nx=3",
                "layer_channels=1,2", "corr_radius=-1", "time_bins=-1", "vel_scale_mps=0",
                "recurrent_dilation=0"]:
        with pytest.raises(FdInputError):
            apply_overrides(make_config(), [bad])
    for bad in ["step_kernel=2", "step_kernel=0"]:
        with pytest.raises(FdInputError, match="model.step_kernel must be an odd kernel size"):
            apply_overrides(make_config(), [bad])


@dataclass(frozen=True)
class _Section:
    k: int = 1
    name: str = "a"


@dataclass(frozen=True)
class _Settings:
    """A settings class like the evaluator's or simdet's: values at the top and a section."""

    seed: int = 0
    scale: float = 1.0
    on: bool = False
    precision: Precision = Precision.FP32
    sizes: tuple[int, ...] = (1,)
    inner: _Section = field(default_factory=_Section)
    out: Path = Path("runs")
    split: str | None = None


def test_generic_settings_overrides_and_strict_records():
    got = pipeline_settings.apply_overrides(
        _Settings(), ["seed=3", "on=yes", "inner.k=4", "name=b", "sizes=(2, 3)", "scale=2",
                      "precision=bf16", "out=/tmp/r"])
    assert got == _Settings(3, 2.0, True, Precision.BF16, (2, 3), _Section(4, "b"), Path("/tmp/r"))
    assert isinstance(got.scale, float)
    assert pipeline_settings.value_paths(_Settings, fixed=("seed",)) == {
        "scale": float, "on": bool, "precision": Precision, "sizes": tuple[int, ...],
        "inner.k": int, "inner.name": str, "out": Path, "split": str | None}
    for bad, msg in [("inner.nope=1", "unknown config key 'inner.nope'"),
                     ("nope=1", "unknown or ambiguous config key 'nope'; known: seed, scale"),
                     ("seed=x", "cannot parse 'x' as int"), ("on=2", "cannot parse '2' as bool"),
                     ("precision=fp8", r"choices: auto, fp32, bf16"), ("seed", "key=value"),
                     ("split=val", "--set split: unsupported field type")]:
        with pytest.raises(FdInputError, match=msg):
            pipeline_settings.apply_overrides(_Settings(), [bad])
    with pytest.raises(FdInputError, match="unknown or ambiguous config key 'seed'; known: scale"):
        pipeline_settings.apply_overrides(_Settings(), ["seed=1"], fixed=("seed",))
    record = to_jsonable(got)
    assert pipeline_settings.from_jsonable(_Settings, record) == got
    assert pipeline_settings.from_jsonable(_Settings, {**record, "split": "val"}).split == "val"
    for change, msg in [({"extra": 1}, "s.json: unknown key 'extra'"),
                        ({"inner": {"k": 4}}, "s.json: missing key 'inner.name'"),
                        ({"seed": "3"}, "s.json: seed = '3' is not a int"),
                        ({"on": 1}, "s.json: on = 1 is not a bool"),
                        ({"seed": True}, "s.json: seed = True is not a int"),
                        ({"sizes": 2}, "s.json: sizes must be a list"),
                        ({"split": 3}, "s.json: split = 3 is not a str")]:
        with pytest.raises(FdInputError, match=msg):
            pipeline_settings.from_jsonable(_Settings, {**record, **change}, "s.json")


def test_config_json_round_trip():
    cfg = apply_overrides(make_config(Method.FUTUREDET, Preset.NUSCENES), ["classes=pedestrian"])
    record = config_to_json(cfg)
    assert record["config_version"] == CONFIG_VERSION == 5
    assert config_from_json(record) == cfg


def test_version_3_record_loads_with_the_3x3_step_conv_it_was_trained_with():
    """Version 3 predates `model.step_kernel`: those runs' step convs are 3 × 3, whatever the
    current default; a run's recorded kernel is kept."""
    record = config_to_json(make_config(Method.FUTUREDET))
    record["config_version"] = 3
    del record["model"]["step_kernel"]
    assert config_from_json(record).model.step_kernel == 3
    record = config_to_json(apply_overrides(make_config(Method.FUTUREDET), ["step_kernel=5"]))
    assert config_from_json(record).model.step_kernel == 5


def test_unknown_or_missing_config_keys_are_errors_naming_them():
    record = config_to_json(make_config(Method.FUTUREDET))
    record["model"]["warp_mode"] = 3  # misspelt: was silently dropped, the default used
    with pytest.raises(FdInputError, match=r"run/config.json: unknown key 'model.warp_mode'"):
        config_from_json(record, "run/config.json")
    record = config_to_json(make_config(Method.FUTUREDET))
    record["extra"] = {}
    with pytest.raises(FdInputError, match="unknown key 'extra'"):
        config_from_json(record)
    record = config_to_json(make_config(Method.FUTUREDET))
    del record["decode"]["mode_beam"]  # a current record is complete: no silent default
    with pytest.raises(FdInputError, match="missing key 'decode.mode_beam'"):
        config_from_json(record)
    record = config_to_json(make_config(Method.FUTUREDET))
    record["model"]["warp_carry"] = "median"
    with pytest.raises(FdInputError, match="model.warp_carry = 'median' is not one of"):
        config_from_json(record)
    with pytest.raises(FdInputError, match="config_version 6: this fd reads run configs of "
                       "version 0 … 5 only"):
        config_from_json({**config_to_json(make_config()), "config_version": 6})


# --- geometry / augmentation ----------------------------------------------------------------

def _points_in_boxes(pts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    d = pts[:, None, :2] - boxes[None, :, :2]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx, ly = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
    return ((np.abs(lx) < boxes[:, 4] / 2) & (np.abs(ly) < boxes[:, 3] / 2)
            & (np.abs(pts[:, None, 2] - boxes[:, 2]) < boxes[:, 5] / 2))


def test_transform_boxes_hand_case_and_inverse():
    m = np.eye(4)
    m[:2, :2] = [[0, -1], [1, 0]]  # +90° about z
    m[:3, 3] = [10, 0, 1]
    box = np.array([[1.0, 0, 0, 2, 4, 1.5, 0.0, 3.0, 0.0]])
    out = transform_boxes(box, m)
    np.testing.assert_allclose(out, [[10, 1, 1, 2, 4, 1.5, math.pi / 2, 0, 3]], atol=1e-12)
    np.testing.assert_allclose(transform_boxes(out, invert_rigid(m)), box, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(flip_x=st.booleans(), flip_y=st.booleans(), rot=st.floats(-math.pi, math.pi),
       scale=st.floats(0.9, 1.1), seed=st.integers(0, 1000))
def test_augmentation_consistent(flip_x, flip_y, rot, scale, seed):
    rng = np.random.default_rng(seed)
    boxes = np.column_stack([rng.uniform(-20, 20, (4, 2)), rng.uniform(-1, 1, 4),
                             rng.uniform(1, 3, 4), rng.uniform(2, 5, 4), rng.uniform(1, 2, 4),
                             rng.uniform(-math.pi, math.pi, 4), rng.uniform(-5, 5, (4, 2))])
    pts = np.column_stack([rng.uniform(-25, 25, (3000, 2)), rng.uniform(-2, 2, 3000),
                           np.zeros((3000, 2))]).astype(np.float32)
    aug = GlobalAug(flip_y=flip_y, flip_x=flip_x, rot_rad=rot, scale=scale)
    before = _points_in_boxes(pts.astype(np.float64), boxes)
    after = _points_in_boxes(aug.points(pts).astype(np.float64), aug.boxes(boxes))
    # float32 points may cross a face; every other membership is preserved
    assert (before != after).sum() <= 2
    assert before.sum() > 0
    # velocity: moving then augmenting == augmenting then moving with the augmented velocity
    moved = boxes.copy()
    moved[:, :2] += boxes[:, 7:9] * 0.5
    a, b = aug.boxes(moved), aug.boxes(boxes)
    np.testing.assert_allclose(a[:, :2], b[:, :2] + b[:, 7:9] * 0.5, atol=1e-9)
    # a box's heading vector maps like a direction
    h = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], -1) @ aug.matrix().T
    np.testing.assert_allclose(np.arctan2(h[:, 1], h[:, 0]), b[:, 6], atol=1e-9)


def test_augmentation_keeps_nan():
    boxes = np.full((1, NUM_STEPS, 9), np.nan)
    boxes[0, 0] = [1, 2, 0, 2, 4, 1.5, 0.2, np.nan, np.nan]
    out = GlobalAug(True, True, 0.3, 1.02).boxes(boxes)
    assert np.isfinite(out[0, 0, :7]).all() and np.isnan(out[0, 0, 7:]).all()
    assert np.isnan(out[0, 1:]).all()


# --- pillars --------------------------------------------------------------------------------

def test_scatter_ops_hand_case():
    v = torch.tensor([[1.0, -1], [3, 5], [2, 0]])
    idx = torch.tensor([1, 0, 1])
    assert scatter_max(v, idx, 2).tolist() == [[3, 5], [2, 0]]
    assert scatter_mean(v, idx, 2).tolist() == [[3, 5], [1.5, -0.5]]


def _naive_pillar_canvas(enc: PillarEncoder, pts: torch.Tensor, grid: GridConfig,
                         batch_size: int) -> torch.Tensor:
    """PointPillars as written: per pillar, ReLU on every point, then the max; empty → 0."""
    ref = torch.zeros(batch_size, enc.out_channels, grid.ny, grid.nx)
    for b in range(batch_size):
        for iy in range(grid.ny):
            for ix in range(grid.nx):
                x0, y0 = grid.x_min_m + ix * grid.pillar_m, grid.y_min_m + iy * grid.pillar_m
                m = ((pts[:, 0] == b) & (pts[:, 1] >= x0) & (pts[:, 1] < x0 + grid.pillar_m)
                     & (pts[:, 2] >= y0) & (pts[:, 2] < y0 + grid.pillar_m)
                     & (pts[:, 3] >= grid.z_min_m) & (pts[:, 3] < grid.z_max_m))
                if not m.any():
                    continue
                p = pts[m]
                half = grid.pillar_m / 2
                h = torch.cat([p[:, 1:6], p[:, 1:4] - p[:, 1:4].mean(0),
                               p[:, 1:3] - torch.tensor([x0 + half, y0 + half])], 1)
                for layer in enc.layers:
                    h = torch.relu(layer.norm(layer.linear(h)))
                    if not layer.last:
                        h = torch.cat([h, h.max(0).values.expand_as(h)], 1)
                ref[b, :, iy, ix] = h.max(0).values
    return ref


def _random_pillar_encoder():
    torch.manual_seed(0)
    grid = GridConfig(-2.0, 2.0, -1.0, 1.0, -3.0, 1.0, 0.5)  # 8 × 4 pillars
    enc = PillarEncoder(grid, (6, 4)).eval()
    for p in enc.parameters():
        torch.nn.init.normal_(p)
    for layer in enc.layers:
        layer.norm.running_mean.uniform_(-0.2, 0.2)
        layer.norm.running_var.uniform_(0.5, 2.0)
    n = 300
    pts = torch.cat([torch.randint(0, 2, (n, 1)).float(), torch.rand(n, 1) * 5 - 2.5,
                     torch.rand(n, 1) * 2.6 - 1.3, torch.rand(n, 1) * 5 - 3.5,
                     torch.rand(n, 2)], 1)
    return grid, enc, pts


def test_pillar_encoder_matches_naive_reference():
    grid, enc, pts = _random_pillar_encoder()
    with torch.no_grad():
        canvas = enc(pts, 2)
        ref = _naive_pillar_canvas(enc, pts, grid, 2)
    assert canvas.shape == (2, 4, grid.ny, grid.nx)
    torch.testing.assert_close(canvas, ref, rtol=1e-5, atol=1e-5)
    keep, cell = pillar_ids(pts, grid)
    assert int((canvas.abs().sum(1) > 0).sum()) == len(torch.unique(cell)) > 10
    assert keep.sum() < len(pts)  # some points fall outside the grid and are dropped


def test_pillar_encoder_gradients_match_naive_reference():
    """The encoder takes the last layer's ReLU after the pillar max (the same function, ReLU
    being monotone) and leaves empty cells at ReLU(−inf) = 0: its weight gradients are the
    naive formulation's (fp32: to summation order), with a channel negative nearly everywhere."""
    grid, enc, pts = _random_pillar_encoder()
    with torch.no_grad():
        enc.layers[1].norm.bias[0] = -50.0  # channel 0 ≤ 0 before the ReLU nearly everywhere
    w = torch.randn(2, 4, grid.ny, grid.nx)
    params = list(enc.parameters())
    got = torch.autograd.grad((enc(pts, 2) * w).sum(), params)
    want = torch.autograd.grad((_naive_pillar_canvas(enc, pts, grid, 2) * w).sum(), params)
    for g, r in zip(got, want):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-4)
    assert enc(pts, 2)[:, 0].abs().max() == 0  # the all-negative channel: 0, not −inf


def test_time_bins_hand_case():
    lags = torch.tensor([0.0, 0.049, 0.051, 0.1, 0.15, 0.2, 0.45, 0.9])
    assert time_bin(lags, 0.1, 5).tolist() == [0, 0, 0, 1, 1, 2, 4, 4]
    grid = GridConfig(-1.0, 1.0, -1.0, 1.0, -3.0, 1.0, 1.0)  # 2 × 2 pillars
    enc = PillarEncoder(grid, (4,), time_bins=3, time_bin_s=0.1).eval()
    # batch 0: pillar (ix 1, iy 0) holds 3 keyframe points and 1 point of lag 0.1;
    # batch 1: pillar (ix 0, iy 1) holds 1 point of lag 0.3 (→ last bin)
    pts = torch.tensor([[0, 0.5, -0.5, 0.0, 0.1, 0.0], [0, 0.6, -0.4, 0.0, 0.1, 0.0],
                        [0, 0.7, -0.3, 0.0, 0.1, 0.0], [0, 0.2, -0.9, 0.0, 0.1, 0.1],
                        [1, -0.5, 0.5, 0.0, 0.1, 0.3]])
    with torch.no_grad():
        canvas = enc(pts, 2)
    assert canvas.shape == (2, 4 + 3, 2, 2) and enc.out_channels == 7
    counts = torch.expm1(canvas[:, 4:])
    expected = torch.zeros(2, 3, 2, 2)
    expected[0, 0, 0, 1], expected[0, 1, 0, 1], expected[1, 2, 1, 0] = 3, 1, 1
    torch.testing.assert_close(counts, expected)


def test_motion_correlation_lights_the_shift_of_a_moving_point():
    counts = torch.zeros(1, 5, 20, 20)
    counts[0, 0, 10, 12] = 1.0  # newest bin: x = 12
    counts[0, 4, 11, 4] = 2.0  # oldest bin: x = 4, y = 11 → moved (+8, −1) pillars
    out = motion_correlation(counts, 4, 8)  # shifts −8, −4, 0, 4, 8 per axis
    assert out.shape == (1, 25, 20, 20)
    at = out[0, :, 10, 12].view(5, 5)  # rows: dy, columns: dx
    # the 3 × 3 dilation lets the one-pillar y offset still match dy = 0, dx = +8
    expected = torch.zeros(5, 5)
    expected[2, 4] = 2.0
    torch.testing.assert_close(at, expected)
    # a static point correlates at zero shift only
    static = torch.zeros(1, 5, 20, 20)
    static[0, 0, 5, 5] = static[0, 4, 5, 5] = 1.0
    s = motion_correlation(static, 4, 8)[0, :, 5, 5].view(5, 5)
    assert s[2, 2] == 1.0 and s.sum() == 1.0


# --- targets --------------------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(x=st.floats(-6.3, 6.3), y=st.floats(-6.3, 6.3), z=st.floats(-3, 3),
       w=st.floats(0.3, 3), ln=st.floats(0.3, 6), h=st.floats(0.5, 3),
       yaw=st.floats(-math.pi + 1e-6, math.pi), vx=st.floats(-10, 10), vy=st.floats(-10, 10))
def test_encode_decode_round_trip(x, y, z, w, ln, h, yaw, vx, vy):
    cfg = tiny()
    box = np.array([[x, y, z, w, ln, h, yaw, vx, vy]])
    ix, iy, inside, code = encode_boxes(box, cfg)
    assert inside.all()
    assert 0 <= code[0, 0] < 1 and 0 <= code[0, 1] < 1
    back = decode_boxes(torch.from_numpy(ix), torch.from_numpy(iy), torch.from_numpy(code), cfg)
    np.testing.assert_allclose(back.numpy(), box, atol=1e-9, rtol=1e-9)


def test_gaussian_radius_values():
    # CenterNet formula; the three candidate radii for a 4 × 2 cell box at overlap 0.1
    r = gaussian_radius(np.array([4.0]), np.array([2.0]), 0.1)
    b3, c3 = -2 * 0.1 * 6, -0.9 * 8
    assert r[0] == pytest.approx(min((6 + math.sqrt(36 - 4 * 8 * 0.9 / 1.1)) / 2,
                                     (12 + math.sqrt(144 - 16 * 0.9 * 8)) / 2,
                                     (b3 + math.sqrt(b3 ** 2 - 16 * 0.1 * c3)) / 2))


def _one_box_frame(method: Method):
    cfg = tiny(method)
    boxes = np.full((2, NUM_STEPS, 9), np.nan)
    for s in range(NUM_STEPS):
        boxes[0, s] = [1.0 + 0.5 * s, -2.0, 0.1, 1.9, 4.5, 1.6, 0.3, 1.0, 0.0]
    boxes[1, :3] = [[2.3, 2.1, 0.2, 0.7, 0.7, 1.8, 0.0, np.nan, np.nan]] * 3
    labels = np.array([0, 1])
    return cfg, boxes, labels


def test_targets_detector_hand_case():
    cfg, boxes, labels = _one_box_frame(Method.DETECTOR)
    t = build_targets(boxes, labels, cfg)
    h, w = cfg.out_shape  # 32 × 32 cells of 0.4 m
    assert t["hm"].shape == (1, 2, h, w)
    # car centre (1.0, −2.0): cell x = (1 + 6.4) / 0.4 = 18.5 → 18, y = 4.4 / 0.4 = 11
    assert t["ind"][0, 0, 0] == 11 * w + 18 and t["mask"][0, 0].sum() == 1
    assert t["hm"][0, 0, 11, 18] == 1.0 and t["hm"][0, 0].max() == 1.0
    np.testing.assert_allclose(t["code"][0, 0, 0, :2], [0.5, 0.0], atol=1e-5)
    # velocity 1 m/s in units of vel_scale_mps (5 m/s)
    assert cfg.target.vel_scale_mps == 5.0
    np.testing.assert_allclose(t["code"][0, 0, 0, 8:], [0.2, 0.0], atol=1e-7)
    # pedestrian without velocity: velocity weights 0, box weights 1
    assert t["weight"][0, 1, 0].tolist() == [1] * 8 + [0, 0]
    assert t["hm"][0, 1, int((2.1 + 6.4) / 0.4), int((2.3 + 6.4) / 0.4)] == 1.0


def test_targets_futuredet_backcast_and_radius():
    cfg, boxes, labels = _one_box_frame(Method.FUTUREDET)
    t = build_targets(boxes, labels, cfg)
    assert t["hm"].shape[0] == NUM_STEPS
    # step 2 car: backcast = (x1 − x2) / 0.5 = −1 m/s = −0.2 in units of 5 m/s
    np.testing.assert_allclose(t["code"][2, 0, 0, 8:], [-0.2, 0.0], atol=1e-6)
    # pedestrian present at steps 0–2 only
    assert t["mask"][:, 1, 0].tolist() == [1, 1, 1, 0, 0, 0, 0]
    # speed 1 m/s: radius factor min(max(1, 1·(i+1)/2), 4) → wider Gaussian at step 6
    assert (t["hm"][6, 0] > 0).sum() > (t["hm"][0, 0] > 0).sum()


def test_targets_faf_trajectory():
    cfg, boxes, labels = _one_box_frame(Method.FAF)
    t = build_targets(boxes, labels, cfg)
    assert t["code"].shape[-1] == code_dim(cfg) == BASE_CODE + 12
    # 0.5 m per 0.5 s step = 1 m/s = 0.2 in units of 5 m/s; decoded back to metres
    np.testing.assert_allclose(t["code"][0, 0, 0, BASE_CODE:], [0.2, 0.0] * 6, atol=1e-6)
    disp = decode_displacements(t["code"][0, 0, :1].astype(np.float64), cfg)
    np.testing.assert_allclose(disp, [[[0.5, 0.0]] * 6], atol=1e-6)
    # pedestrian has steps 0–2: displacements 1, 2 known (zero), the rest weight 0
    assert t["weight"][0, 1, 0, BASE_CODE:].tolist() == [1] * 4 + [0] * 8


def test_decode_step_recovers_encoded_boxes():
    cfg, boxes, labels = _one_box_frame(Method.DETECTOR)
    t = build_targets(boxes, labels, cfg)
    h, w = cfg.out_shape
    hm = torch.full((1, 2, h, w), -10.0)
    code = torch.zeros((1, 2, code_dim(cfg), h, w))
    for c in range(2):
        i = int(t["ind"][0, c, 0])
        hm[0, c].view(-1)[i] = 3.0
        code[0, c].view(code.shape[2], -1)[:, i] = torch.from_numpy(t["code"][0, c, 0])
    out = decode_step(hm, code, cfg)[0]
    assert out["labels"].tolist() == [0, 1]
    np.testing.assert_allclose(out["boxes"][0].numpy(), boxes[0, 0], atol=1e-5)
    np.testing.assert_allclose(out["boxes"][1, :7].numpy(), boxes[1, 0, :7], atol=1e-5)
    assert out["scores"][0] == pytest.approx(1 / (1 + math.exp(-3)))
    # steps ≥ 1 use decode.future_score_threshold, step 0 decode.score_threshold
    hm[0, 1] -= 4.0  # the pedestrian peak: sigmoid(−1) = 0.27
    cfg2 = replace(cfg, decode=replace(cfg.decode, score_threshold=0.5,
                                       future_score_threshold=0.2))
    assert decode_step(hm, code, cfg2, 0)[0]["labels"].tolist() == [0]
    assert decode_step(hm, code, cfg2, 3)[0]["labels"].tolist() == [0, 1]


# --- losses and model -----------------------------------------------------------------------

def test_focal_loss_hand_case():
    logits = torch.zeros((1, 1, 1, 1, 2))  # p = 0.5 everywhere
    target = torch.tensor([1.0, 0.5]).view(1, 1, 1, 1, 2)
    ind = torch.zeros((1, 1, 1, 1), dtype=torch.long)
    mask = torch.ones((1, 1, 1, 1))
    # pos: −log(0.5)·0.25; neg at cell 1: −log(0.5)·0.25·0.5⁴; cell 0 has (1 − gt)⁴ = 0
    expect = math.log(2) * 0.25 * (1 + 0.5 ** 4)
    assert focal_loss(logits, target, ind, mask).item() == pytest.approx(expect, rel=1e-5)


def test_regression_loss_zero_at_target_and_weighted():
    cfg, boxes, labels = _one_box_frame(Method.DETECTOR)
    # centre-only velocity, plain L1, weight 1 per code unit
    cfg = replace(cfg, target=replace(cfg.target, dense_vel_radius=0, vel_huber_beta=0.0,
                                      vel_code_weight=1.0))
    t = {k: torch.from_numpy(v)[None] for k, v in build_targets(boxes, labels, cfg).items()}
    h, w = cfg.out_shape
    code = torch.zeros((1, 1, 2, BASE_CODE, h, w))
    for c in range(2):
        i = int(t["ind"][0, 0, c, 0])
        code[0, 0, c].view(BASE_CODE, -1)[:, i] = t["code"][0, 0, c, 0]
    assert regression_loss(code, t, cfg).abs().max() < 1e-6
    code[0, 0, 0].view(BASE_CODE, -1)[8, int(t["ind"][0, 0, 0, 0])] += 1.0  # vx off by 1
    # one code unit (5 m/s) × vel_code_weight 1.0, averaged over the one car
    assert regression_loss(code, t, cfg)[0, 0].item() == pytest.approx(1.0, rel=1e-3)
    # Huber (β = 2): 0.5 · 1² / 2 = 0.25 for the same error; the box entries stay L1
    huber = replace(cfg, target=replace(cfg.target, vel_huber_beta=2.0))
    assert regression_loss(code, t, huber)[0, 0].item() == pytest.approx(0.25, rel=1e-3)
    code[0, 0, 0].view(BASE_CODE, -1)[2, int(t["ind"][0, 0, 0, 0])] += 0.5  # z off by 0.5 m
    assert regression_loss(code, t, huber)[0, 0].item() == pytest.approx(0.75, rel=1e-3)


def test_dense_velocity_targets_and_loss():
    cfg = tiny(Method.DETECTOR, "dense_vel_radius=1")
    boxes = np.full((2, NUM_STEPS, 9), np.nan)
    # two cars 0.8 m (2 cells) apart in x, ±5 m/s: centres in cells x = 18 and x = 20, y = 11
    boxes[0, 0] = [1.0, -2.0, 0.1, 1.9, 4.5, 1.6, 0.3, 5.0, 0.0]
    boxes[1, 0] = [1.8, -2.0, 0.1, 1.9, 4.5, 1.6, 0.3, -5.0, 0.0]
    t = build_targets(boxes, np.array([0, 0]), cfg)
    assert t["vel_map"].shape == (1, 2, 2, *cfg.out_shape)
    w = t["vel_w"][0, 0]
    assert w.sum() == 15 and w[10:13, 17:22].all()  # 3 × 3 around each, sharing column 19
    vx = t["vel_map"][0, 0, 0, 11]
    # nearest centre wins: 17, 18 → +1 (5 m/s in units of 5), 20, 21 → −1; 19 is a tie
    assert vx[17] == vx[18] == 1.0 and vx[20] == vx[21] == -1.0 and abs(vx[19]) == 1.0
    # the loss: zero at the targets, and a 0.5 error on one cell (Huber β = 1: 0.125) × weight
    # 2, summed over cells and averaged over the 2 cars
    h, wd = cfg.out_shape
    code = torch.zeros((1, 1, 2, BASE_CODE, h, wd))
    code[0, 0, :, 8:10] = torch.from_numpy(t["vel_map"][0])
    batch = {k: torch.from_numpy(v)[None] for k, v in t.items()}
    assert dense_velocity_loss(code, batch, cfg).abs().max() < 1e-6
    code[0, 0, 0, 8, 11, 17] += 0.5
    assert dense_velocity_loss(code, batch, cfg)[0, 0].item() == pytest.approx(
        0.125 * 2.0 / 2, rel=1e-4)
    # with dense targets the centre loss leaves the velocity entries alone
    assert regression_loss(code, batch, cfg)[0, 0].item() == pytest.approx(
        regression_loss(torch.where(torch.arange(BASE_CODE).view(1, 1, 1, -1, 1, 1) >= 8,
                                    torch.zeros(()), code), batch, cfg)[0, 0].item())


@pytest.mark.parametrize("method", list(Method))
def test_detector_shapes(method):
    cfg = tiny(method)
    model = Detector(cfg).eval()
    pts = torch.cat([torch.zeros(50, 1), torch.rand(50, 2) * 10 - 5, torch.rand(50, 3)], 1)
    with torch.no_grad():
        hm, code, _ = model(pts, 1)
    h, w = cfg.out_shape
    assert hm.shape == (1, cfg.num_steps, 2, h, w)
    assert code.shape == (1, cfg.num_steps, 2, code_dim(cfg), h, w)


def test_motion_inputs_reach_the_heads():
    """With lag bins and the correlation on, moving a point's lag changes the output."""
    cfg = tiny(Method.DETECTOR, "time_bins=5", "corr_step=2", "corr_radius=4",
               "time_min_z_m=-10")
    torch.manual_seed(0)
    model = Detector(cfg).eval()
    assert model.encoder.out_channels == 8 + 5 + 25
    with torch.no_grad():  # blind the PointNet to the lag: only the new channels can see it
        model.encoder.layers[0].linear.weight[:, 4] = 0.0
    pts = torch.cat([torch.zeros(60, 1), torch.rand(60, 2) * 10 - 5, torch.rand(60, 3)], 1)
    pts[:, 5] = 0.0
    older = pts.clone()
    older[:30, 5] = 0.45
    with torch.no_grad():
        a, b = model(pts, 1), model(older, 1)
    assert a[0].shape == (1, 1, 2, *cfg.out_shape)
    assert not torch.allclose(a[0], b[0])


def test_recurrent_features_path():
    """Step i's output depends on step i−1's features through the recurrent block only."""
    cfg = tiny(Method.FUTUREDET)
    heads = StepHeads(16, cfg).eval()
    x = torch.randn(1, 16, 8, 8)
    with torch.no_grad():
        hm_a, _, _ = heads(x)
        heads.rec[2][0].weight.add_(0.5)  # the block feeding step 3 from step 2
        hm_b, _, _ = heads(x)
    diff = (hm_a - hm_b).abs().flatten(2).amax(2)[0]  # (S, C)
    assert diff[:3].max() == 0 and (diff[3:] > 0).all()
    no_rec = StepHeads(16, replace(cfg, model=replace(cfg.model, recurrent=False)))
    assert len(no_rec.rec) == 0


@pytest.mark.parametrize(("kernel", "stride", "dilation"), [(1, 1, 1), (3, 1, 1), (3, 2, 1),
                                                            (3, 1, 2)])
def test_step_conv_equals_the_conv_of_the_concatenation(kernel, stride, dilation):
    """The step conv, computed as two convolutions of its weight's input halves, is the conv-bn-
    relu of cat([shared, prev], 1) it replaced: outputs and every gradient to fp32 rounding,
    and the state-dict keys of the `_conv_bn` it was built from (old runs load)."""
    torch.manual_seed(0)
    split = _CatConvBN(*_conv_bn(7, 5, kernel, stride, dilation))
    plain = _conv_bn(7, 5, kernel, stride, dilation)
    plain.load_state_dict(split.state_dict())
    assert list(split.state_dict()) == list(plain.state_dict())
    a = torch.randn(2, 4, 9, 9, requires_grad=True)
    b = torch.randn(2, 3, 9, 9, requires_grad=True)
    ys = split(a, b)
    yp = plain(torch.cat([a, b], 1))
    side = 9 if stride == 1 else 5
    assert ys.shape == (2, 5, side, side) and (ys > 0).any()
    torch.testing.assert_close(ys, yp, rtol=0, atol=1e-5)
    g = torch.randn_like(ys)
    grads_s = torch.autograd.grad(ys, [a, b, split[0].weight, split[1].weight], g)
    grads_p = torch.autograd.grad(yp, [a, b, plain[0].weight, plain[1].weight], g)
    for gs, gp in zip(grads_s, grads_p):
        torch.testing.assert_close(gs, gp, rtol=0, atol=1e-4)


@pytest.mark.parametrize(("dilation", "kernel", "reach"), [(1, 3, 3), (3, 3, 6), (1, 1, 2),
                                                           (3, 1, 5)])
def test_recurrent_dilation_and_step_kernel_set_the_step_shift(dilation, kernel, reach):
    """Step 1's features at a cell see inputs ±reach cells away: shared conv ±1, recurrent
    block ±1 (one 3×3 conv) or ±(1 + d) (plus a dilated conv), step conv ±1 (3 × 3) or 0
    (`model.step_kernel=1`)."""
    torch.manual_seed(0)
    cfg = tiny(Method.FUTUREDET)
    cfg = replace(cfg, model=replace(cfg.model, recurrent_dilation=dilation, warp_modes=0,
                                     step_kernel=kernel))
    heads = StepHeads(16, cfg).eval()
    x = torch.randn(1, 16, 21, 21, requires_grad=True)
    heads.run_steps(heads.shared(x))[0][1][0, :, 10, 10].sum().backward()
    rows, cols = torch.nonzero(x.grad[0].abs().sum(0), as_tuple=True)
    assert (rows - 10).abs().max() == reach and (cols - 10).abs().max() == reach


def test_scatter_max_gradient_matches_autograd_reference():
    torch.manual_seed(1)
    v = torch.randn(40, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 6, (40,))
    idx[:6] = torch.arange(6)
    w = torch.randn(6, 3, dtype=torch.float64)
    (scatter_max(v, idx, 6) * w).sum().backward()
    ref_v = v.detach().clone().requires_grad_(True)
    ref = torch.stack([ref_v[idx == i].max(0).values for i in range(6)])
    (ref * w).sum().backward()
    torch.testing.assert_close(v.grad, ref_v.grad)


def test_futuredet_per_step_targets_decode_to_step_boxes():
    cfg, boxes, labels = _one_box_frame(Method.FUTUREDET)
    t = build_targets(boxes, labels, cfg)
    w = cfg.out_shape[1]
    for s in range(NUM_STEPS):
        n = int(t["mask"][s].sum())
        ind = torch.from_numpy(t["ind"][s][t["mask"][s] > 0])
        code = torch.from_numpy(t["code"][s][t["mask"][s] > 0]).double()
        got = decode_boxes(ind % w, ind // w, code, cfg).numpy()
        want = boxes[labels.argsort()][:, s][np.isfinite(boxes[:, s, 0])]
        assert n == len(want)
        np.testing.assert_allclose(got[:, :7], want[:, :7], atol=1e-5)
        if s:  # velocity slot: backcast to the previous step
            prev = boxes[:, s - 1][np.isfinite(boxes[:, s, 0])]
            np.testing.assert_allclose(want[:, :2] + got[:, 7:9] * 0.5, prev[:, :2], atol=1e-5)


# --- warped recurrence ----------------------------------------------------------------------

def test_forward_splat_hand_case():
    """Two modes: a cell moved by (+1.25, −2) lands on (+1, −2) with its mode weight, the other
    mode keeps it in place; a cell moved off the grid is dropped; collisions add up."""
    src = torch.zeros(1, 2, 2, 4, 5)
    src[0, :, :, 3, 1] = torch.tensor([2.0, 1.0])
    src[0, 0, :, 0, 4] = 7.0  # mode 0 moves it off the right edge
    src[0, 0, :, 1, 2] = 1.0  # stays put where the moved cell's mode-0 copy lands: they add
    disp = torch.zeros(1, 2, 2, 4, 5)
    disp[0, 0, :, 3, 1] = torch.tensor([1.25, -2.0])
    disp[0, 0, 0, 0, 4] = 3.0
    weight = torch.zeros(1, 2, 4, 5)
    weight[0, 0], weight[0, 1] = 0.75, 0.25
    out = forward_splat(src, disp, weight)
    expect = torch.zeros(1, 2, 4, 5)
    expect[0, :, 1, 2] = 0.75 * torch.tensor([2.0, 1.0]) + 0.75
    expect[0, :, 3, 1] = 0.25 * torch.tensor([2.0, 1.0])
    assert torch.allclose(out, expect)


def test_forward_splat_gradient_reaches_features_and_weights():
    src = torch.rand(1, 2, 3, 6, 6, requires_grad=True)
    disp = torch.full((1, 2, 2, 6, 6), 2.0)
    wt = torch.rand(1, 2, 6, 6, requires_grad=True)
    out = forward_splat(src, disp, wt)
    assert out[..., :2, :].abs().sum() == 0 and out[..., :, :2].abs().sum() == 0
    out[..., 2:, 2:].sum().backward()
    assert src.grad[..., :4, :4].abs().min() > 0 and wt.grad[..., :4, :4].abs().min() > 0
    assert src.grad[..., 4:, :].abs().sum() == 0  # those cells left the grid


def test_warp_moves_step_features_beyond_the_receptive_field():
    """With a predicted displacement of 10 cells per step, step 1's features at a cell depend
    on inputs 10 cells away — beyond the ±3 cells of the conv-only recurrence."""
    torch.manual_seed(0)
    cfg = tiny(Method.FUTUREDET, "warp_modes=1", "warp_max_code=8")
    heads = StepHeads(16, cfg).eval()
    cells = 10.0
    with torch.no_grad():  # no step-0 velocity; flow residual of step 0 → 1: dx of `cells`
        heads.heads[0][1].weight.zero_()
        heads.heads[0][1].bias.zero_()
        heads.flow[0].weight.zero_()
        heads.flow[0].bias[0] = cells / heads.code_to_cells
    x = torch.randn(1, 16, 32, 32, requires_grad=True)
    heads.run_steps(heads.shared(x))[0][1][0, :, 16, 20].sum().backward()
    _, cols = torch.nonzero(x.grad[0].abs().sum(0), as_tuple=True)
    assert (cols < 20 - 6).any()  # inputs around column 10 reach column 20
    assert (cols - 10).abs().min() <= 1


def test_warp_loss_winner_takes_all():
    """Two modes; the object cell's target is matched by mode 1: loss is its CE only; a
    background cell adds warp_bg_weight × the mean mode error w.r.t. the constant-velocity
    base at step 0 only."""
    cfg = tiny(Method.FUTUREDET, "warp_modes=2", "warp_bg_weight=0.5", "warp_mode_weight=1",
               "vel_huber_beta=0")
    s1 = NUM_STEPS - 1
    flow = torch.zeros(1, s1, 2, 3, 1, 2)
    flow[0, 0, 1, 0, 0, 0] = 1.0  # mode 1 predicts dx = 1 on the object cell, mode 0 dx = 0
    flow[0, 0, 0, 2, 0, 0] = 2.0  # but mode 0 has the larger logit
    flow[0, 0, :, 1, 0, 1] = 0.4  # background cell: both modes predict dy = 0.4
    flow[0, 1, :, 1, 0, 1] = 0.4  # the same at step 1 → 2: not pulled (chains drift there)
    batch = {"flow_map": torch.zeros(1, s1, 2, 1, 2), "flow_w": torch.zeros(1, s1, 1, 2),
             "mask": torch.zeros(1, NUM_STEPS, 2, 4)}
    batch["flow_map"][0, 0, 0, 0, 0] = 1.0
    batch["flow_w"][0, 0, 0, 0] = 1.0
    batch["mask"][0, 0, 0, 0] = 1.0
    loss = warp_loss(flow, batch, cfg, torch.zeros(1, 2, 1, 2))
    ce = -math.log(math.exp(0.0) / (math.exp(2.0) + math.exp(0.0)))
    assert loss[0].item() == pytest.approx(ce + 0.5 * 0.4, rel=1e-4)
    assert loss[1:].abs().max().item() < 1e-6
    # with a constant-velocity base of dy = 0.4 − 0.1 there, only the residual 0.1 is pulled
    base0 = torch.zeros(1, 2, 1, 2)
    base0[0, 1, 0, 1] = 0.3
    loss = warp_loss(flow, batch, cfg, base0)
    assert loss[0].item() == pytest.approx(ce + 0.5 * 0.1, rel=1e-4)


def test_flow_targets_hold_the_step_displacement():
    cfg = tiny(Method.FUTUREDET, "warp_modes=2", "warp_radius=1")
    boxes = np.full((1, NUM_STEPS, 9), np.nan)
    for s in range(NUM_STEPS):
        boxes[0, s] = [1.0 + 2.0 * s, -3.0, 0.0, 2.0, 4.5, 1.6, 0.0, 4.0, 0.0]
    boxes[0, 4:] = np.nan  # unknown from step 4: displacement 3 → 4 unknown
    t = build_targets(boxes, np.array([0]), cfg)
    fm, fw = t["flow_map"], t["flow_w"]
    assert fm.shape == (NUM_STEPS - 1, 2, *cfg.out_shape)
    unit = cfg.target.vel_scale_mps * cfg.data.step_dt_s
    for s in range(3):
        on = fw[s] > 0
        assert on.sum() == 9  # the 3 × 3 cells around the step-s centre
        assert np.allclose(fm[s, 0][on], 2.0 / unit) and np.allclose(fm[s, 1][on], 0.0)
    assert fw[3:].sum() == 0


def test_step0_weight_mixes_the_step_losses():
    """total = Σ_s w_s (hm_s + loc·reg_s) / Σ_s w_s with w_0 = step0_weight, w_s = 1 after."""
    torch.manual_seed(0)
    cfg = tiny(Method.FUTUREDET, "warp_modes=0", "step0_weight=3", "dense_vel_radius=0")
    h, w = cfg.out_shape
    boxes = np.full((1, NUM_STEPS, 9), np.nan)
    for s in range(NUM_STEPS):
        boxes[0, s] = [0.5 * s, 0.0, 0.0, 2.0, 4.5, 1.6, 0.0, 1.0, 0.0]
    targets = build_targets(boxes, np.array([0]), cfg)
    batch = {k: torch.from_numpy(v)[None] for k, v in targets.items()}
    hm = torch.randn(1, NUM_STEPS, 2, h, w)
    code = torch.randn(1, NUM_STEPS, 2, code_dim(cfg), h, w)
    per_step = (focal_loss(hm, batch["hm"], batch["ind"], batch["mask"])
                + cfg.target.loc_weight * regression_loss(code, batch, cfg)).sum(1)
    expect = (3 * per_step[0] + per_step[1:].sum()) / (3 + NUM_STEPS - 1)
    total, _ = detection_loss(hm, code, batch, cfg)
    assert total.item() == pytest.approx(expect.item(), rel=1e-5)


def test_old_run_config_loads_to_the_values_it_loaded_to_before():
    """tests/data/futuredet_config_v0.json is the config.json the code before config_version
    wrote for `fd train --config futuredet --max-steps 3` on a toy world (small grid); it
    loaded to exactly its own values (and, since version 2, the pillar encoder without a map;
    since version 3, trajectory-level copy-paste; since version 4, the 3 × 3 step conv; since version 5, its two gates as
    `decode.gate_m`)."""
    old = json.loads(V0_CONFIG.read_text())
    assert "config_version" not in old
    cfg = config_from_json(old)
    now = to_jsonable(cfg)
    added = {k: now["model"].pop(k) for k in ("encoder", "map_channel", "voxel_z_m",
                                              "voxel_channels", "step_kernel")}
    assert added == {"encoder": "pillars", "map_channel": False, "voxel_z_m": 1.0,
                     "voxel_channels": [16, 32], "step_kernel": 3}
    # and the loader / layout keys, with the values those runs ran with
    later = {"train": {"memory_format": "channels_last", "compile": False},
             "data": {"point_cache": False, "paste_level": "trajectory"}}
    # version 5 keys the gates by class: the same two values under decode.gate_m
    decode = dict(old["decode"])
    later["decode"] = {"gate_m": {"car": decode.pop("gate_car_m"),
                                  "pedestrian": decode.pop("gate_pedestrian_m")}}
    expect = {**old, "decode": decode}
    assert now == {k: {**v, **later.get(k, {})} if isinstance(v, dict) else v
                   for k, v in expect.items()}
    assert cfg.method is Method.FUTUREDET and cfg.grid.pillar_m == 0.2
    assert (cfg.model.warp_modes, cfg.model.warp_carry) == (2, WarpCarry.STRONGEST)


def test_version_1_run_configs_load_with_the_layout_and_loader_they_ran_with():
    """Version 1 (before train.memory_format, train.compile, data.point_cache): channels_last,
    eager, sweeps read from their files — what those runs did; version 2 records are kept."""
    v1 = config_to_json(make_config(Method.FUTUREDET))
    v1["config_version"] = 1
    for section, key in [("train", "memory_format"), ("train", "compile"),
                         ("data", "point_cache")]:
        del v1[section][key]
    cfg = config_from_json(v1)
    assert cfg.train.memory_format is MemoryFormat.CHANNELS_LAST
    assert (cfg.train.compile, cfg.data.point_cache) == (False, False)
    assert config_from_json(config_to_json(make_config())).train.memory_format is \
        MemoryFormat.AUTO
    unversioned = json.loads(V0_CONFIG.read_text())
    assert config_from_json(unversioned).train.memory_format is MemoryFormat.CHANNELS_LAST


def test_old_run_configs_lacking_later_keys_load_as_trained():
    """Unversioned records from before a field existed: warp_modes, step0_weight and
    warp_carry take the values those runs were trained with (as before: 0, 1, mean); any other
    missing key its default (as before); an unknown key is now an error."""
    old = json.loads(V0_CONFIG.read_text())
    del old["model"]["warp_modes"], old["target"]["step0_weight"], old["model"]["warp_carry"]
    del old["decode"]["mode_beam"], old["model"]["time_bins"]
    cfg = config_from_json(old)
    assert (cfg.model.warp_modes, cfg.target.step0_weight) == (0, 1.0)
    assert cfg.model.warp_carry is WarpCarry.MEAN
    assert (cfg.decode.mode_beam, cfg.model.time_bins) == (5, 5)
    warped = json.loads(V0_CONFIG.read_text())
    del warped["model"]["warp_carry"]  # warped runs recorded before the strongest-arrival carry
    cfg = config_from_json(warped)
    assert cfg.model.warp_modes == 2 and cfg.model.warp_carry is WarpCarry.MEAN
    assert make_config(Method.FUTUREDET).model.warp_carry is WarpCarry.STRONGEST
    # the migration fills only unversioned records
    current = config_to_json(make_config(Method.FUTUREDET))
    assert migrate_config(current) == to_jsonable(make_config(Method.FUTUREDET))
    warped["model"]["warp_modez"] = 2
    with pytest.raises(FdInputError, match="unknown key 'model.warp_modez'"):
        config_from_json(warped)


def test_strongest_arrival_hand_case():
    """Three cells land on (row 1, col 3): scores 0.5, 0.25 and 0.5 — the two strongest tie and
    their codes are averaged; a cell landing alone keeps its code and score; a cell that
    leaves the grid and a zero-score cell carry nothing."""
    score = torch.zeros(1, 2, 3, 5)
    code = torch.zeros(1, 2, 2, 3, 5)
    disp = torch.zeros(1, 2, 2, 3, 5)
    for (m, y, x), (s, dx, c) in {(0, 1, 0): (0.5, 3.0, (1.0, 2.0)),
                                  (1, 1, 2): (0.25, 0.6, (9.0, 9.0)),
                                  (0, 1, 3): (0.5, 0.2, (3.0, 0.0)),
                                  (0, 0, 0): (0.75, 1.0, (4.0, -4.0)),
                                  (1, 2, 4): (0.9, 1.0, (5.0, 5.0)),
                                  (0, 2, 0): (0.0, 1.0, (6.0, 6.0))}.items():
        score[0, m, y, x], disp[0, m, 0, y, x], code[0, m, :, y, x] = s, dx, torch.tensor(c)
    out, best = strongest_arrival(score, code, disp)
    expect = torch.zeros(1, 2, 3, 5)
    expect[0, :, 1, 3] = torch.tensor([2.0, 1.0])
    expect[0, :, 0, 1] = torch.tensor([4.0, -4.0])
    assert torch.equal(out, expect)
    want = torch.zeros(1, 3, 5)
    want[0, 1, 3], want[0, 0, 1] = 0.5, 0.75
    assert torch.equal(best, want)


@pytest.mark.parametrize("carry", list(WarpCarry))
def test_carried_velocity_of_a_car_whose_velocity_fades_ahead_of_it(carry):
    """A car moving 4 cells per step whose regressed velocity fades linearly to 0 over the 4
    cells ahead of its centre (as a velocity head trained near centres may): every one of those
    cells lands on the centre's destination. With zero residuals (pure constant velocity) the
    strongest arrival carries the centre's velocity for all six steps; the weighted mean of the
    arrivals slows the car to 0.69 of its speed at the first step, so its chain falls behind —
    the decay `scripts/research/chain_probe.py --zero-residuals` measured on a run with that
    carry."""
    cfg = tiny(Method.FUTUREDET, "warp_modes=2", f"warp_carry={carry.value}")
    heads = StepHeads(16, cfg)
    v_cells, h, w = 4.0, 9, 48
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    ahead = (xs - 4).float()
    objectness = torch.exp(-(ahead ** 2 + (ys - 4) ** 2) / 8.0)[None]  # σ = 2 cells
    base = torch.zeros(1, 2, h, w)
    base[:, 0] = (v_cells * (1 - ahead.clamp(min=0) / v_cells).clamp(min=0)
                  * (objectness[0] > 0.05)) / heads.code_to_cells
    features = torch.randn(1, 4, h, w)
    x, speeds = 4, []  # the chain from the centre: x += its displacement at every step
    for _ in range(NUM_STEPS - 1):
        x += round(base[0, 0, 4, x].item() * heads.code_to_cells)
        flow = torch.cat([base[:, None].expand(-1, 2, -1, -1, -1), torch.zeros(1, 2, 1, h, w)], 2)
        moved, objectness, base = warp_step(features, flow, objectness,
                                            max_code=heads.warp_max_code,
                                            code_to_cells=heads.code_to_cells,
                                            carry=heads.warp_carry)
        assert moved.shape == (1, 4 + 3, h, w)
        speeds.append(base[0, 0, 4, x].item() * heads.code_to_cells)
    if carry is WarpCarry.STRONGEST:
        assert speeds == pytest.approx([v_cells] * (NUM_STEPS - 1))
        assert x == 4 + (NUM_STEPS - 1) * v_cells
        assert objectness[0, 4, x] == pytest.approx(1.0)
    else:
        assert speeds[0] < 0.7 * v_cells and x < 4 + (NUM_STEPS - 1) * v_cells
