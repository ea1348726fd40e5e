"""Simulated detector: statistics (recall vs range and points, score vs quality), determinism."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from pipeline.classes import PerClass
from pipeline.errors import FdInputError
from pipeline.schemas import DETECTIONS, GT_BOXES, GT_TRACKS, SAMPLES
from pipeline.simdet import SimDetConfig, detection_probability, simulate_detections, write_simdet

N_SAMPLES, PER_SAMPLE = 20, 100


def make_world(seed: int = 0, points: int = 200):
    """20 samples, ego at (0, 0); 100 cars per sample at ranges uniform in [0, 80) m."""
    rng = np.random.default_rng(seed)
    samples, tracks, boxes = [], [], []
    for s in range(N_SAMPLES):
        tok = f"s{s:02d}"
        samples.append({
            "sample_token": tok, "scene_token": "sc", "scene_name": "sc", "split": "val",
            "timestamp_us": s * 500_000, "frame_idx": s, "prev_token": "", "next_token": "",
            "lidar_token": "l", "lidar_path": "x.bin",
            **{c: 0.0 for c in ("ego_x_m", "ego_y_m", "ego_z_m", "ego_qx", "ego_qy", "ego_qz",
                                "ego_yaw_rad", "lidar_x_m", "lidar_y_m", "lidar_z_m",
                                "lidar_qx", "lidar_qy", "lidar_qz")},
            "ego_qw": 1.0, "lidar_qw": 1.0, "lidar_to_global": list(np.eye(4).reshape(16)),
            "num_sweeps": 1, "num_missing_sweeps": 0})
        r = rng.uniform(0, 80, PER_SAMPLE)
        th = rng.uniform(-np.pi, np.pi, PER_SAMPLE)
        for i in range(PER_SAMPLE):
            inst = f"i{i:03d}"
            pts = 0 if i % 10 == 0 else points  # every 10th object has no LiDAR points
            tracks.append({"sample_token": tok, "instance_token": inst, "annotation_token": "a",
                           "category": "vehicle.car", "class": "car", "num_lidar_pts": pts,
                           "num_radar_pts": 0, "visibility": 4, "ego_dist_m": float(r[i]),
                           "steps_available": 7, "annotations_after": 10, "complete": True,
                           "subclass": "static"})
            boxes.append({"sample_token": tok, "instance_token": inst, "step": 0,
                          "annotation_token": "a", "timestamp_us": s * 500_000,
                          "x_m": r[i] * np.cos(th[i]), "y_m": r[i] * np.sin(th[i]), "z_m": 1.0,
                          "w_m": 1.9, "l_m": 4.5, "h_m": 1.6, "yaw_rad": 0.3,
                          "vx_mps": 1.0, "vy_mps": None})
    return (pa.Table.from_pylist(samples, schema=SAMPLES),
            pa.Table.from_pylist(tracks, schema=GT_TRACKS),
            pa.Table.from_pylist(boxes, schema=GT_BOXES))


@pytest.fixture(scope="module")
def world():
    return make_world()


@pytest.fixture(scope="module")
def dets(world):
    return simulate_detections(*world, SimDetConfig(seed=3))


def _joined(world, dets):
    """TP detections with their GT range and position error."""
    _, tracks, boxes = world
    tp = dets.filter(pc.is_valid(dets.column("source_instance_token")))
    key = lambda t, c: pc.binary_join_element_wise(t.column("sample_token"), t.column(c), "/")
    idx = pc.index_in(key(tp, "source_instance_token"), value_set=key(boxes, "instance_token")
                      .combine_chunks()).to_numpy()
    err = np.hypot(tp.column("x_m").to_numpy() - boxes.column("x_m").to_numpy()[idx],
                   tp.column("y_m").to_numpy() - boxes.column("y_m").to_numpy()[idx])
    return tp, tracks.column("ego_dist_m").to_numpy()[idx], err, idx


def test_schema_and_ids(dets):
    assert dets.schema.names[:len(DETECTIONS.names)] == DETECTIONS.names
    assert dets.schema.names[-1] == "source_instance_token"
    assert set(dets.column("method").to_pylist()) == {"simdet"}
    assert set(dets.column("class").to_pylist()) <= {"car", "pedestrian"}
    s = dets.column("score").to_numpy()
    assert s.min() >= 0.01 and s.max() <= 0.99
    # detection_id = rank by descending score within each sample
    for tok in ("s00", "s07"):
        d = dets.filter(pc.equal(dets.column("sample_token"), tok))
        ids = d.column("detection_id").to_numpy()
        assert sorted(ids.tolist()) == list(range(d.num_rows))
        assert np.all(np.diff(d.column("score").to_numpy()[np.argsort(ids)]) <= 0)


def test_recall_falls_with_range(world, dets):
    _, tracks, _ = world
    _tp, _dist, _, idx = _joined(world, dets)
    has_pts = tracks.column("num_lidar_pts").to_numpy() > 0
    all_dist = tracks.column("ego_dist_m").to_numpy()
    edges = [0, 20, 40, 50, 60, 80]
    recall = [np.mean(np.isin(np.flatnonzero(has_pts & (all_dist >= a) & (all_dist < b)), idx))
              for a, b in itertools.pairwise(edges)]
    assert recall[0] > 0.85 and recall[1] > 0.75
    assert all(np.diff(recall) < 0.02)  # non-increasing up to sampling noise
    assert 0.3 < recall[3] < 0.7  # 50–60 m straddles range_half_m = 55 m
    assert recall[4] == 0.0  # beyond max_range_m nothing is detected
    # objects without LiDAR points are never detected
    assert not np.isin(np.flatnonzero(~has_pts), idx).any()


def test_detection_probability_points_and_range():
    c = SimDetConfig()
    p = detection_probability(np.array([0, 0, 0, 55, 70]), np.array([1, 10, 1000, 1000, 1000]), c)
    assert p[0] < p[1] < p[2]
    assert p[2] == pytest.approx(0.97 / (1 + np.exp(-55 / 6)), rel=1e-9)
    assert p[3] == pytest.approx(0.97 * 0.5, rel=1e-9)
    assert p[4] == 0.0
    assert detection_probability(np.array([10.0]), np.array([0]), c)[0] == 0.0


def test_scores_correlate_with_quality(world, dets):
    tp, dist, err, _ = _joined(world, dets)
    score = tp.column("score").to_numpy()
    rank = lambda a: np.argsort(np.argsort(a))
    assert np.corrcoef(rank(score), rank(err))[0, 1] < -0.3
    fp = dets.filter(pc.is_null(dets.column("source_instance_token")))
    assert np.mean(fp.column("score").to_numpy()) < np.mean(score) - 0.2
    # position noise grows with range
    assert np.median(err[dist > 35]) > np.median(err[dist < 15])


def test_false_positive_rate(dets):
    fp = dets.filter(pc.is_null(dets.column("source_instance_token")))
    cars = pc.sum(pc.equal(fp.column("class"), "car")).as_py()
    peds = pc.sum(pc.equal(fp.column("class"), "pedestrian")).as_py()
    # Poisson(2) and Poisson(1) per sample over 20 samples: means 40 and 20
    assert 20 <= cars <= 60 and 6 <= peds <= 36
    r = np.hypot(fp.column("x_m").to_numpy(), fp.column("y_m").to_numpy())
    assert r.max() <= 60.0


def test_noise_levels(world):
    dets = simulate_detections(*world, SimDetConfig(seed=3, velocity="central"))
    tp, dist, err, _idx = _joined(world, dets)
    near = dist < 10
    # centre σ per axis ≈ 0.10 + 0.004·d ≤ 0.14 m → radial error median ≈ 1.18 σ
    assert 0.08 < np.median(err[near]) < 0.2
    vx = tp.column("vx_mps").to_numpy()
    vy = tp.column("vy_mps").to_numpy()
    assert abs(np.mean(vx) - 1.0) < 0.02 and abs(np.mean(vy)) < 0.02  # NULL vy counts as 0
    assert 0.15 < np.std(vx) < 0.25  # σ = 0.1 + 0.1·|v| = 0.2


def test_deterministic_with_seed(world):
    a = simulate_detections(*world, SimDetConfig(seed=5))
    b = simulate_detections(*world, SimDetConfig(seed=5))
    c = simulate_detections(*world, SimDetConfig(seed=6))
    assert a.equals(b)
    assert not a.equals(c)


def test_no_noise_no_fp_is_identity(world):
    cfg = SimDetConfig(p_max=1.0, range_half_m=1e6, max_range_m=1e6, points_scale=1e-6,
                       pos_sigma_m=0, pos_sigma_per_m=0, z_sigma_m=0, size_sigma_frac=0,
                       yaw_sigma_rad=0, vel_sigma_mps=0, vel_sigma_frac=0,
                       fp_per_sample=PerClass(car=0, pedestrian=0))
    d = simulate_detections(*world, cfg)
    assert d.num_rows == int(0.9 * N_SAMPLES * PER_SAMPLE)  # all but the point-less tenth
    _tp, _, err, _ = _joined(world, d)
    assert err.max() < 1e-12
    assert set(d.column("w_m").to_pylist()) == {1.9}


NOISELESS = {"p_max": 1.0, "range_half_m": 1e6, "max_range_m": 1e6, "points_scale": 1e-6,
             "pos_sigma_m": 0, "pos_sigma_per_m": 0, "z_sigma_m": 0, "size_sigma_frac": 0,
             "yaw_sigma_rad": 0, "vel_sigma_mps": 0, "vel_sigma_frac": 0,
             "fp_per_sample": PerClass(car=0, pedestrian=0)}


def test_past_velocity_is_the_backward_difference():
    """One car at x = 0, 1, 4 m at t = 0, 0.5, 1.5 s (a scene of 3 keyframes, uneven Δt), its
    devkit velocity 7 m/s everywhere: past velocity 0 (no previous keyframe), 1 / 0.5 = 2,
    3 / 1.0 = 3 m/s; central keeps the devkit's 7."""
    samples, tracks, boxes = make_world()
    ts = [0, 500_000, 1_500_000]
    toks = ["s00", "s01", "s02"]
    samples = samples.filter(pc.is_in(samples.column("sample_token"), pa.array(toks)))
    samples = samples.set_column(samples.schema.get_field_index("prev_token"), "prev_token",
                                 pa.array(["", "s00", "s01"]))
    samples = samples.set_column(samples.schema.get_field_index("timestamp_us"), "timestamp_us",
                                 pa.array(ts, pa.int64()))
    keep = lambda t: t.filter(pc.and_(pc.is_in(t.column("sample_token"), pa.array(toks)),
                                      pc.equal(t.column("instance_token"), "i001")))
    tracks, boxes = keep(tracks), keep(boxes).sort_by("sample_token")
    for col, vals in (("x_m", [0.0, 1.0, 4.0]), ("y_m", [5.0, 5.0, 5.0]),
                      ("timestamp_us", ts), ("vx_mps", [7.0] * 3), ("vy_mps", [0.0] * 3)):
        typ = boxes.schema.field(col).type
        boxes = boxes.set_column(boxes.schema.get_field_index(col), col, pa.array(vals, typ))
    for velocity, want in (("past", [0.0, 2.0, 3.0]), ("central", [7.0] * 3)):
        d = simulate_detections(samples, tracks, boxes,
                                SimDetConfig(velocity=velocity, **NOISELESS)).sort_by(
            "sample_token")
        assert d.column("vx_mps").to_pylist() == pytest.approx(want, abs=1e-12)
        assert d.column("vy_mps").to_pylist() == pytest.approx([0.0] * 3, abs=1e-12)
    with pytest.raises(FdInputError, match="unknown simulated velocity 'future'"):
        SimDetConfig(velocity="future")


def test_config_validation():
    with pytest.raises(FdInputError, match="p_max"):
        SimDetConfig(p_max=1.5)
    with pytest.raises(FdInputError, match="vel_sigma_mps"):
        SimDetConfig(vel_sigma_mps=-1)


def test_write_simdet(tmp_path, world):
    samples, tracks, boxes = world
    ws = tmp_path / "W"
    for name, t in (("samples", samples), ("gt_tracks", tracks), ("gt_boxes", boxes),
                    ("sweeps", pa.table({"sample_token": ["s00"]}))):
        (ws / name).mkdir(parents=True)
        pq.write_table(t, ws / name / "sc.parquet")
    (ws / "prepare.json").write_text("{}")
    out, det = write_simdet(ws, config=SimDetConfig(seed=1))
    assert out == ws / "detections" / "simdet.parquet"
    assert pq.read_table(out).equals(det)
    cfg = json.loads((ws / "detections" / "simdet.json").read_text())
    assert cfg["simulated"] is True and "simulated" in cfg["note"]
    assert cfg["config"]["seed"] == 1
    with pytest.raises(FdInputError, match="split 'train'"):
        write_simdet(ws, split="train")
