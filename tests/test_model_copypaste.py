"""Trajectory copy-paste: database, caps, consistency of pasted futures, collisions."""

from __future__ import annotations

import numpy as np
import pytest
from toyworld import make_toy_workspace

from futuredet.augment import GlobalAug
from futuredet.config import apply_overrides, make_config
from futuredet.copypaste import (
    build_database,
    load_database,
    paste,
    points_in_moving_box,
    points_in_moving_boxes,
    save_database,
)
from futuredet.data import FrameDataset
from futuredet.frames import load_frames, load_points
from pipeline.geometry import bev_iou
from pipeline.schemas import SUBCLASSES
from pipeline.workspace import Workspace


def _read_only(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """3 scenes × 3 frames of 5 cars and 3 pedestrians; its arrays are read-only, so no test
    can change what the others see."""
    root = make_toy_workspace(tmp_path_factory.mktemp("cp"), scenes=3, frames=3, nsweeps=3,
                              cars=5, pedestrians=3, extent_m=30, ground_points=500)
    cfg = apply_overrides(make_config(), ["nsweeps=3", "paste_min_pts=1"])
    frames = load_frames(Workspace(root), cfg, "train")
    db = build_database(frames, cfg)
    for f in frames:
        _read_only(f.boxes, f.labels, f.num_lidar_pts, f.sweep_to_keyframe, f.dt_s)
    _read_only(db.boxes, db.labels, db.subclass, db.points, db.offsets)
    return cfg, frames, db


def test_database_entries(world, tmp_path):
    _cfg, frames, db = world
    # every toy future is complete: 9 frames × 8 objects, in the three subclasses' code order
    assert len(db) == sum(len(f.labels) for f in frames) == 72
    assert SUBCLASSES == ("static", "linear", "nonlinear")
    assert set(db.subclass.tolist()) <= {0, 1, 2} and np.isfinite(db.boxes).all()
    for e in range(0, len(db), 7):
        p = db.entry_points(e)
        assert len(p) > 0 and points_in_moving_box(p, db.boxes[e, 0]).all()
    # sweep points (lag > 0) of a moving object sit behind its keyframe box
    moving = np.flatnonzero(np.hypot(db.boxes[:, 0, 7], db.boxes[:, 0, 8]) > 3)
    assert len(moving) and (db.entry_points(moving[0])[:, 4] > 0).any()
    save_database(db, tmp_path)
    back = load_database(tmp_path)
    for a, b in zip((db.boxes, db.labels, db.subclass, db.points, db.offsets),
                    (back.boxes, back.labels, back.subclass, back.points, back.offsets)):
        np.testing.assert_array_equal(a, b)
    assert load_database(tmp_path / "none") is None


def _bev(b):
    return (b[:, 0], b[:, 1], b[:, 3], b[:, 4], b[:, 6])


@pytest.mark.parametrize("seed", range(6))
def test_points_in_moving_boxes_equals_one_box_at_a_time(seed):
    """The reach pre-filter changes nothing: each box's indices are exactly the brute-force
    mask's, for fast boxes, lagged sweep points, boxes on the same x and points on the
    slices' edges."""
    rng = np.random.default_rng(seed)
    n, m = 4000, 40
    pts = np.zeros((n, 5), np.float32)
    pts[:, :3] = rng.uniform([-20, -20, -1], [20, 20, 3], (n, 3))
    pts[:, 4] = rng.choice([0.0, 0.05, 0.3, 0.45], n)
    boxes = np.zeros((m, 9))
    boxes[:, :3] = rng.uniform([-20, -20, 0], [20, 20, 1.5], (m, 3))
    boxes[:, 3:6] = rng.uniform([0.5, 0.5, 1.0], [3, 6, 2.5], (m, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, m)
    boxes[:, 7:9] = rng.uniform(-15, 15, (m, 2)) * (rng.random((m, 1)) < 0.7)
    boxes[::7, 7:9] = np.nan  # a box with no velocity: not moved
    boxes[1::5, 0] = boxes[0, 0]
    pts[:200, :2] = boxes[rng.integers(0, m, 200), :2]  # points on box centres
    got = points_in_moving_boxes(pts, boxes)
    want = [np.flatnonzero(points_in_moving_box(pts, b)) for b in boxes]
    assert [g.tolist() for g in got] == [w.tolist() for w in want]
    assert sum(len(w) for w in want) > 200
    # hits that only the speed × lag term of the reach finds
    far = [np.hypot(*(pts[w, :2] - b[:2]).T) > 0.5 * np.hypot(b[3], b[4]) for w, b in
           zip(want, boxes)]
    assert sum(int(f.sum()) for f in far) > 20
    assert [len(g) for g in points_in_moving_boxes(pts[:0], boxes[:3])] == [0, 0, 0]


@pytest.mark.parametrize("seed", range(6))
def test_paste_consistent_and_collision_free(world, seed):
    cfg, frames, db = world
    cfg = apply_overrides(cfg, ["paste_static=2", "paste_linear=3", "paste_nonlinear=6"])
    frame = frames[seed % len(frames)]
    pts = load_points(frame, cfg)
    rng = np.random.default_rng(seed)
    out_pts, boxes, labels, entries = paste(pts, frame.boxes, frame.labels, db, rng, cfg)
    m = len(frame.boxes)
    pasted = boxes[m:]
    assert len(pasted) == len(entries) == len(labels) - m > 0
    counts = np.bincount(db.subclass[entries], minlength=3)
    assert counts[0] <= 2 and counts[1] <= 3 and counts[2] <= 6
    np.testing.assert_array_equal(labels[m:], db.labels[entries])
    for b, e in zip(pasted, entries):
        src = db.boxes[e]
        # the whole future is moved with the object: one rotation about the sensor maps
        # every step of the source trajectory onto the pasted one
        rot = np.arctan2(b[0, 1], b[0, 0]) - np.arctan2(src[0, 1], src[0, 0])
        np.testing.assert_allclose(GlobalAug(rot_rad=rot).boxes(src), b, atol=1e-6)
        assert np.linalg.norm(b[6, :2] - b[0, :2]) == pytest.approx(
            np.linalg.norm(src[6, :2] - src[0, :2]))
        inside = points_in_moving_box(out_pts, b[0])
        assert inside.sum() >= len(db.entry_points(e))
    # no pasted box overlaps any other box at any step
    for s in range(7):
        allb = boxes[:, s]
        for i in range(m, len(boxes)):
            others = np.delete(np.arange(len(boxes)), i)
            a = np.repeat(allb[i:i + 1], len(others), 0)
            assert (bev_iou(_bev(a), _bev(allb[others])) == 0).all()


def test_dataset_applies_copy_paste_deterministically(world):
    cfg, frames, db = world
    assert cfg.data.copy_paste
    ds = FrameDataset(frames, cfg, train=True, seed=3, database=db)
    a, b = ds[1], ds[1]
    plain = FrameDataset(frames, apply_overrides(cfg, ["copy_paste=false"]), train=True, seed=3)[1]
    assert a["mask"].sum() == b["mask"].sum() and (a["points"] == b["points"]).all()
    assert a["mask"].sum() > plain["mask"].sum()


def test_empty_database_round_trip(tmp_path, world):
    cfg, frames, _ = world
    empty = build_database(frames[:0], cfg)
    assert len(empty) == 0
    save_database(empty, tmp_path)
    back = load_database(tmp_path)
    assert len(back) == 0 and back.boxes.shape == (0, 7, 9)
    pts = np.zeros((4, 5), np.float32)
    out = paste(pts, frames[0].boxes, frames[0].labels, back, np.random.default_rng(0), cfg)
    assert len(out[3]) == 0 and out[0] is pts


@pytest.mark.parametrize("seed", range(4))
def test_object_level_paste_keeps_step_0_only(world, seed):
    """`data.paste_level=object`: the same draw as trajectory level, each pasted entry with its
    rotated step-0 box and NaN future boxes, so targets gain pasted objects at step 0 only."""
    from futuredet.targets import build_targets

    cfg, frames, db = world
    cfg_t = apply_overrides(cfg, ["paste_static=2", "paste_linear=3", "paste_nonlinear=6"])
    cfg_o = apply_overrides(cfg_t, ["paste_level=object"])
    frame = frames[seed % len(frames)]
    pts = load_points(frame, cfg)
    m = len(frame.boxes)
    _, boxes_t, _, ent_t = paste(pts, frame.boxes, frame.labels, db, np.random.default_rng(seed),
                                 cfg_t)
    pts_o, boxes_o, labels_o, ent_o = paste(pts, frame.boxes, frame.labels, db,
                                            np.random.default_rng(seed), cfg_o)
    assert len(ent_o) >= len(ent_t) > 0  # only step 0 can collide at object level
    assert set(ent_t.tolist()) <= set(ent_o.tolist())
    pasted = boxes_o[m:]
    assert np.isfinite(pasted[:, 0]).all() and np.isnan(pasted[:, 1:]).all()
    for b, e in zip(pasted, ent_o):
        src = db.boxes[e]
        rot = np.arctan2(b[0, 1], b[0, 0]) - np.arctan2(src[0, 1], src[0, 0])
        np.testing.assert_allclose(GlobalAug(rot_rad=rot).boxes(src)[0], b[0], atol=1e-6)
        assert points_in_moving_box(pts_o, b[0]).sum() >= len(db.entry_points(e))
    plain = build_targets(frame.boxes, frame.labels, cfg_o)["mask"].sum(axis=(1, 2))
    obj = build_targets(boxes_o, labels_o, cfg_o)["mask"].sum(axis=(1, 2))
    assert obj[0] == plain[0] + len(ent_o)
    np.testing.assert_array_equal(obj[1:], plain[1:])
