"""The map channel (`model.map_channel=true`): the raster of a hand-made mask under a known
pose, the real scene's semantic prior through fd's reader against the devkit's MapMask, the
raster following the augmentation, copy-paste keeping pasted cars on the mask, training and
inference through the CLI, old run records, and the missing-map error."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tiny
import torch
from tiny import unchanged
from toyworld import add_toy_map, make_toy_workspace
from typer.testing import CliRunner

import futuredet.data as data_mod
from fd.cli import app, main
from futuredet.augment import GlobalAug
from futuredet.config import (
    CONFIG_VERSION,
    Encoder,
    GridConfig,
    Method,
    apply_overrides,
    config_from_json,
    config_to_json,
    make_config,
)
from futuredet.copypaste import TrajectoryDB, build_database, paste
from futuredet.data import FrameDataset
from futuredet.frames import load_frames, load_points
from futuredet.infer import load_run
from futuredet.maps import MapLayer, bev_raster, lidar_to_global_xy, read_mask
from futuredet.train import train
from pipeline.errors import FdInputError
from pipeline.io import to_jsonable
from pipeline.workspace import Workspace

SMALL = tiny.overrides("num_workers=0", "validate=false", tiny.NO_CACHE)  # map_world is shared
TOY = {**tiny.TOY, "ego_xy": (40.0, 40.0)}
V1_CONFIG = Path(__file__).parent / "data" / "futuredet_config_v1.json"


def _road_mask() -> np.ndarray:
    """80 × 80 m at 0.1 m/px: a north–south road over global x ∈ [42, 50) m (px 420 … 499)."""
    mask = np.zeros((800, 800), np.uint8)
    mask[:, 420:500] = 255
    return mask


@pytest.fixture(scope="module")
def map_world(tmp_path_factory) -> Path:
    """A toy workspace (ego at global (40, 40), yaw 0.3) with `_road_mask` as its map; never
    written after it is made."""
    root = make_toy_workspace(tmp_path_factory.mktemp("map_toy"), **TOY)
    add_toy_map(root, _road_mask())
    with unchanged(root, "map_world"):
        yield root


def _args(*extra: str) -> list[str]:
    return [a for s in [*SMALL, *extra] for a in ("--set", s)]


@pytest.fixture(scope="module")
def map_run(map_world, tmp_path_factory) -> Path:
    """A FutureDet run with the map channel, 1 step, trained through the CLI."""
    run = tmp_path_factory.mktemp("map_run") / "run"
    res = CliRunner().invoke(app, ["train", "--data", str(map_world), "--out", str(run),
                                   "--config", "futuredet", "--max-steps", "1",
                                   *_args("model.map_channel=true")])
    assert res.exit_code == 0, res.output
    return run


# --- the raster -----------------------------------------------------------------------------

def test_raster_of_a_hand_made_mask_under_a_known_pose():
    """4 × 4 cells of 1 m; the LiDAR frame turned by +90° and moved to (10.2, 5.3); a 20 × 20
    mask of 1 m/px. Cell (iy, ix) has centre (ix − 1.5, iy − 1.5) → global x = 10.2 − (iy − 1.5)
    = 11.7 − iy, y = 5.3 + (ix − 1.5) = 3.8 + ix → px = round(x) = 12 − iy,
    py = round(20 − y) = round(16.2 − ix) = 16 − ix."""
    grid = GridConfig(x_min_m=-2, x_max_m=2, y_min_m=-2, y_max_m=2, pillar_m=1.0)
    on = np.zeros((20, 20), bool)
    on[16, 12] = True  # cell (iy 0, ix 0)
    on[13, 11] = True  # cell (iy 1, ix 3)
    on[0, 0] = True  # no cell lands here
    l2g = np.eye(4)
    l2g[:2, :2] = [[0, -1], [1, 0]]
    l2g[:3, 3] = [10.2, 5.3, 1.8]
    layer = MapLayer(on, 1.0)
    expect = np.zeros((1, 4, 4), np.float32)
    expect[0, 0, 0] = expect[0, 1, 3] = 1
    np.testing.assert_array_equal(bev_raster(layer, l2g, grid), expect)
    # the points flipped in y (y → −y): augmented cell (iy, ix) shows original (3 − iy, ix)
    flipped = np.zeros((1, 4, 4), np.float32)
    flipped[0, 3, 0] = flipped[0, 2, 3] = 1
    np.testing.assert_array_equal(bev_raster(layer, l2g, grid, GlobalAug(flip_y=True).matrix()),
                                  flipped)
    # a quarter turn of the points, (x, y) → (−y, x): original cell (iy 0, ix 0), centre
    # (−1.5, −1.5), moves to (1.5, −1.5) = cell (0, 3); (1, 3), centre (1.5, −0.5), to (3, 2)
    turned = np.zeros((1, 4, 4), np.float32)
    turned[0, 0, 3] = turned[0, 3, 2] = 1
    np.testing.assert_array_equal(
        bev_raster(layer, l2g, grid, GlobalAug(rot_rad=np.pi / 2).matrix()), turned)
    # moved off the image: every cell is off the mask
    far = l2g.copy()
    far[:2, 3] = [-50.0, 5.3]
    assert bev_raster(layer, far, grid).sum() == 0


@pytest.mark.slow
def test_real_scene_mask_matches_devkit_mapmask(real_root, real_nusc, real_workspace):
    """fd's reader and lookup against MapMask.is_on_mask on the real scene's semantic prior
    (decoded twice: ≈ 15 s, 1.5 GB), and every keyframe's raster has the LiDAR cell on the
    drivable area (the scene's ego positions all are)."""
    from nuscenes.utils.map_mask import MapMask

    path = real_root / "maps" / "93406b464a165eaba6d9de76ca09f5da.png"
    layer = read_mask(path, 0.4)
    ego = np.array([real_nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2]
                    for sd in real_nusc.sample_data if sd["channel"] == "LIDAR_TOP"])
    rng = np.random.default_rng(0)
    xy = np.concatenate([ego, ego[rng.integers(0, len(ego), 3000)]
                         + rng.uniform(-40, 40, (3000, 2))])
    mine = layer.lookup(xy)
    devkit = MapMask(str(path), resolution=0.4).is_on_mask(xy[:, 0], xy[:, 1])
    np.testing.assert_array_equal(mine, devkit)
    assert mine[:len(ego)].all() and 0.05 < mine.mean() < 0.95
    cfg = apply_overrides(make_config(), ["model.map_channel=true", "nsweeps=1"])
    frames = load_frames(Workspace(real_workspace), cfg, None)
    assert len(frames) == 41 and {f.map_file for f in frames} == {path}
    cell = cfg.grid.ny // 2, cfg.grid.nx // 2  # centre (0.2, 0.2) m, next to the sensor
    rasters = np.stack([bev_raster(layer, f.lidar_to_global, cfg.grid) for f in frames])
    assert rasters[:, 0, cell[0], cell[1]].all()
    assert 0.05 < rasters.mean() < 0.95


def _cells(pts: np.ndarray, grid: GridConfig) -> tuple[np.ndarray, np.ndarray]:
    ix = np.floor((pts[:, 0] - grid.x_min_m) / grid.pillar_m).astype(int)
    iy = np.floor((pts[:, 1] - grid.y_min_m) / grid.pillar_m).astype(int)
    return iy, ix


def _clear_of_the_kerbs(glob: np.ndarray) -> np.ndarray:
    """Points at least 1 m from the road's edges (global x 42 and 50 m)."""
    return (np.abs(glob[:, 0] - 42) > 1) & (np.abs(glob[:, 0] - 50) > 1)


def test_map_channel_follows_the_augmentation(map_world):
    """A point on (off) the road lies on an on (off) cell of the raster after any flip,
    rotation and scale of the points; the dataset's own augmentation does the same."""
    cfg = apply_overrides(make_config(), [*SMALL, "model.map_channel=true", "copy_paste=false"])
    frames = load_frames(Workspace(map_world), cfg, "train")
    frame = frames[0]
    layer = read_mask(frame.map_file, 0.2)
    pts = load_points(frame, cfg)
    glob = lidar_to_global_xy(pts[:, :2], frame.lidar_to_global)
    road = layer.lookup(glob)
    clear = _clear_of_the_kerbs(glob)
    assert road[clear].any() and (~road[clear]).any()
    augs = [GlobalAug(), GlobalAug(flip_x=True), GlobalAug(flip_y=True, rot_rad=0.35),
            GlobalAug(flip_x=True, flip_y=True, rot_rad=-0.3, scale=1.05),
            GlobalAug(rot_rad=np.pi / 8, scale=0.95)]
    for aug in augs:
        moved = aug.points(pts)
        raster = bev_raster(layer, frame.lidar_to_global, cfg.grid, aug.matrix())[0]
        iy, ix = _cells(moved, cfg.grid)
        inside = clear & (ix >= 0) & (ix < cfg.grid.nx) & (iy >= 0) & (iy < cfg.grid.ny)
        assert inside.sum() > 1000
        np.testing.assert_array_equal(raster[iy[inside], ix[inside]] == 1, road[inside])
    ds = FrameDataset(frames, cfg, train=True, seed=3)
    for i in range(len(frames)):
        item = ds[i]
        aug = GlobalAug.sample(np.random.default_rng([3, 0, i]), cfg)
        pts = load_points(frames[i], cfg)
        np.testing.assert_array_equal(item["points"].numpy(), aug.points(pts))
        glob = lidar_to_global_xy(pts[:, :2], frames[i].lidar_to_global)
        iy, ix = _cells(item["points"].numpy(), cfg.grid)
        inside = _clear_of_the_kerbs(glob) & (ix >= 0) & (ix < cfg.grid.nx) & (iy >= 0) \
            & (iy < cfg.grid.ny)
        assert item["map"].shape == (1, cfg.grid.ny, cfg.grid.nx)
        np.testing.assert_array_equal(item["map"][0].numpy()[iy[inside], ix[inside]] == 1,
                                      layer.lookup(glob[inside]))
    plain = FrameDataset(frames, apply_overrides(cfg, ["augment=false"]), train=False)[0]
    np.testing.assert_array_equal(plain["map"].numpy(),
                                  bev_raster(layer, frame.lidar_to_global, cfg.grid))


# --- copy-paste -----------------------------------------------------------------------------

def _trajectory(x0: float, dx: float, y: float = 0.0, size=(1.9, 4.5, 1.6)) -> np.ndarray:
    """(7, 9) boxes moving by dx per step along x."""
    b = np.zeros((7, 9))
    b[:, 0] = x0 + dx * np.arange(7)
    b[:, 1] = y
    b[:, 3:6] = size
    b[:, 7] = dx / 0.5
    return b


def test_pasted_cars_stay_on_the_mask():
    """Three linear entries, no rotation, an empty frame, a mask x < 10 m: the car inside it
    is pasted; the car driving out of it at step 5 and the car starting beyond it are
    rejected; the pedestrian beyond it is not checked. Without the mask all four paste."""
    cfg = apply_overrides(make_config(), ["paste_rotate=false", "paste_linear=4"])
    boxes = np.stack([_trajectory(0, 1, y=0), _trajectory(5, 1, y=10),
                      _trajectory(12, -0.2, y=20), _trajectory(20, 0.5, y=-10,
                                                                size=(0.7, 0.7, 1.8))])
    pts = np.zeros((4, 5), np.float32)
    pts[:, :2] = boxes[:, 0, :2]
    db = TrajectoryDB(boxes, np.array([0, 0, 0, 1]), np.ones(4, np.int64), pts,
                      np.arange(5, dtype=np.int64))
    empty = np.zeros((0, 7, 9))

    def on_map(xy):
        return xy[:, 0] < 10

    _, _, labels, pasted = paste(np.zeros((0, 5), np.float32), empty, np.zeros(0, np.int64), db,
                                 np.random.default_rng(0), cfg, on_map=on_map)
    assert sorted(pasted.tolist()) == [0, 3] and sorted(labels.tolist()) == [0, 1]
    _, _, _, pasted = paste(np.zeros((0, 5), np.float32), empty, np.zeros(0, np.int64), db,
                            np.random.default_rng(0), cfg)
    assert sorted(pasted.tolist()) == [0, 1, 2, 3]


def test_dataset_pastes_cars_only_on_the_map(map_world, tmp_path, monkeypatch):
    """Through FrameDataset: with an all-off mask no car is pasted, with an all-on mask cars
    are; with the map channel off the mask is not consulted."""
    cfg = apply_overrides(make_config(), [*SMALL, "model.map_channel=true", "paste_linear=4",
                                          "paste_static=4", "paste_nonlinear=4"])
    frames = load_frames(Workspace(map_world), cfg, "train")
    db = build_database(frames, cfg)
    assert (db.labels == 0).sum() >= 4
    calls = []
    original = data_mod.paste

    def spy(*args, **kw):
        out = original(*args, **kw)
        calls.append((kw.get("on_map") is not None, db.labels[out[3]].tolist()))
        return out

    monkeypatch.setattr(data_mod, "paste", spy)
    pasted = {}
    for name, value in (("off", 0), ("on", 255)):
        png = tmp_path / f"{name}.png"
        shutil.copy(add_toy_map(tmp_path / name, np.full((800, 800), value, np.uint8)), png)
        ds = FrameDataset([replace(f, map_file=png) for f in frames], cfg, train=True,
                          database=db)
        calls.clear()
        for epoch in range(3):
            ds.epoch = epoch
            for i in range(len(frames)):
                ds[i]
        assert all(c[0] for c in calls)
        pasted[name] = [label for c in calls for label in c[1]]
    assert 0 not in pasted["off"] and 1 in pasted["off"]
    assert pasted["on"].count(0) >= 4
    calls.clear()
    FrameDataset(frames, apply_overrides(cfg, ["model.map_channel=false"]), train=True,
                 database=db)[0]
    assert calls and not calls[0][0]


# --- runs -----------------------------------------------------------------------------------

@pytest.mark.slow
def test_cli_train_and_infer_with_the_map_channel(map_world, map_run, tmp_path):
    saved = json.loads((map_run / "config.json").read_text())
    assert saved["config_version"] == CONFIG_VERSION == 5
    assert saved["model"]["map_channel"] is True and saved["model"]["encoder"] == "pillars"
    cfg, model = load_run(map_run)
    assert cfg.model.map_channel and model.backbone.blocks[0][0][0].in_channels == 16 + 5 + 1
    out = tmp_path / "p.parquet"
    res = CliRunner().invoke(app, ["infer", "--run", str(map_run), "--data", str(map_world),
                                   "--split", "train", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.exists()
    with pytest.raises(ValueError, match="pass the batch's map raster"):
        model(torch.zeros((1, 6)), 1)


def test_version_2_record_without_the_encoder_keys_loads_as_pillars():
    """The training fast path's commits wrote version 2 before the encoder and map keys were
    merged in (the default world's 5-epoch FutureDet run of docs/results/training_speed.md is
    one): such a record loads as pillars without a map and trajectory copy-paste."""
    record = config_to_json(make_config(Method.FUTUREDET))
    record["config_version"] = 2
    for key in ("encoder", "map_channel", "voxel_z_m", "voxel_channels", "step_kernel"):
        del record["model"][key]
    del record["data"]["paste_level"]
    cfg = config_from_json(record)
    want = make_config(Method.FUTUREDET)
    assert cfg == replace(want, model=replace(want.model, step_kernel=3))
    assert cfg.model.encoder is Encoder.PILLARS and cfg.model.map_channel is False


@pytest.mark.slow
def test_old_run_record_loads_as_pillars_without_a_map(map_world, tmp_path):
    """tests/data/futuredet_config_v1.json is the config.json `fd train --config futuredet
    --max-steps 1` wrote (version 1, the toy settings of SMALL) before these keys existed: it
    loads as the pillar encoder without a map, and a run recorded with it infers."""
    old = json.loads(V1_CONFIG.read_text())
    assert old["config_version"] == 1 and "encoder" not in old["model"]
    cfg = config_from_json(old)
    assert cfg.model.encoder is Encoder.PILLARS and cfg.model.map_channel is False
    assert (cfg.model.voxel_z_m, cfg.model.voxel_channels) == (1.0, (16, 32))
    now = to_jsonable(cfg)
    for key in ("encoder", "map_channel", "voxel_z_m", "voxel_channels"):
        del now["model"][key]
    assert now["model"].pop("step_kernel") == 3
    assert (now["train"].pop("memory_format"), now["train"].pop("compile"),
            now["data"].pop("point_cache"), now["data"].pop("paste_level")) == \
        ("channels_last", False, False, "trajectory")
    # version 5 keys the gates by class: the same two values under decode.gate_m
    gates = now["decode"].pop("gate_m")
    assert gates == {"car": old["decode"]["gate_car_m"],
                     "pedestrian": old["decode"]["gate_pedestrian_m"]}
    now["decode"].update(gate_car_m=gates["car"], gate_pedestrian_m=gates["pedestrian"])
    assert now == {k: v for k, v in old.items() if k != "config_version"}
    run = tmp_path / "old"
    train(cfg, map_world, run, max_steps=1, progress=False)
    (run / "config.json").write_text(V1_CONFIG.read_text())  # as the old fd wrote it
    res = CliRunner().invoke(app, ["infer", "--run", str(run), "--data", str(map_world),
                                   "--split", "train", "--out", str(tmp_path / "p.parquet")])
    assert res.exit_code == 0, res.output
    with pytest.raises(FdInputError, match="config_version 6: this fd reads run configs of "
                       "version 0 … 5 only"):
        config_from_json({**old, "config_version": 6})


def _run_cli(args: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("fd: error:"), err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def test_missing_map_is_one_line_and_writes_nothing(map_run, tmp_path, capsys):
    ws = make_toy_workspace(tmp_path / "ws", **TOY)  # its own dataroot: files are removed
    add_toy_map(ws, _road_mask()).unlink()
    run = tmp_path / "run"
    train_args = ["train", "--data", str(ws), "--out", str(run), "--max-steps", "1",
                  *_args("model.map_channel=true")]
    err = _run_cli(train_args, capsys)
    assert f"map file {ws / 'maps' / 'toymap.png'} not found" in err
    assert not run.exists()
    out = tmp_path / "p.parquet"
    infer_args = ["infer", "--run", str(map_run), "--data", str(ws), "--split", "train",
                  "--out", str(out)]
    assert "toymap.png not found" in _run_cli(infer_args, capsys)
    assert not out.exists()
    (ws / "maps" / "toymap.png").write_bytes(b"not a png")
    assert "cannot read map file" in _run_cli(train_args, capsys)
    assert not run.exists()
    (ws / "toy" / "map.json").write_text(json.dumps([{"filename": "maps/toymap.png",
                                                      "log_tokens": []}]))
    assert "scene scene0 has no map record" in _run_cli(train_args, capsys)
    (ws / "toy" / "map.json").unlink()
    assert "map table (model.map_channel) not found" in _run_cli(train_args, capsys)
    assert not run.exists() and not out.exists()
    # the option off: the map tables are not read
    res = CliRunner().invoke(app, ["train", "--data", str(ws), "--out", str(run),
                                   "--max-steps", "1", *_args()])
    assert res.exit_code == 0, res.output
