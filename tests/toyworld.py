"""Test fixture: a tiny prepared workspace of boxes moving at constant velocity, points sampled
inside them plus a ground plane, K sweeps per keyframe (no devkit needed).

Not a simulator (that is `fd synth`); just enough structure that a detector can overfit it.
Tests import it as `toyworld` (pytest puts tests/ on the path); `benchmarks/model.py`, run as
`python -m benchmarks.model` from the repository root, as `tests.toyworld`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.geometry import motion_subclass
from pipeline.io import write_json_atomic, write_parquet_atomic
from pipeline.schemas import (
    GT_BOXES,
    GT_TRACKS,
    HORIZON_STEPS,
    KEYFRAME_STEP_S,
    NUM_STEPS,
    SAMPLES,
    SWEEPS,
    mat16,
)

_SIZES = {"car": (1.9, 4.5, 1.6), "pedestrian": (0.7, 0.7, 1.8)}


def make_toy_workspace(root: Path, *, scenes: int = 1, frames: int = 4, nsweeps: int = 2,
                       cars: int = 3, pedestrians: int = 2, seed: int = 0,
                       extent_m: float = 20.0, points_per_object: int = 150,
                       ground_points: int = 2000, split: str = "train",
                       car_speed_max_mps: float = 8.0) -> Path:
    """Write `root`/{samples,sweeps,gt_tracks,gt_boxes}/toy.parquet, prepare.json and point
    files under `root`/data. Ego at the global origin with yaw 0.3 rad and z 1.8 m (so the
    keyframe LiDAR frame differs from the global frame). Returns root."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    data = root / "data"
    (data / "samples").mkdir(parents=True, exist_ok=True)
    (data / "sweeps").mkdir(parents=True, exist_ok=True)
    ego_yaw, ego_t = 0.3, np.array([5.0, -3.0, 1.8])
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    l2g = np.eye(4)
    l2g[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    l2g[:3, 3] = ego_t
    sm, sw, tr, bx = [], [], [], []
    for sc in range(scenes):
        classes = ["car"] * cars + ["pedestrian"] * pedestrians
        n_obj = len(classes)
        # object states in the LiDAR frame at frame 0; constant velocity
        pos = rng.uniform(-extent_m, extent_m, (n_obj, 2))
        yaw = rng.uniform(-np.pi, np.pi, n_obj)
        speed = np.where(np.array(classes) == "car", rng.uniform(0, car_speed_max_mps, n_obj),
                         rng.uniform(0, 1.5, n_obj))
        vel = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None]
        total = frames + NUM_STEPS
        tokens = [f"s{sc}f{f}" for f in range(frames)]
        for f in range(frames):
            t_key = KEYFRAME_STEP_S * f
            tok = tokens[f]
            sweep_rows = []
            for k in range(nsweeps):
                dt = 0.05 * k
                t = t_key - dt
                ground_xy = rng.uniform(-extent_m - 5, extent_m + 5, (ground_points, 2))
                ground_z = np.full(ground_points, -1.8) + rng.normal(0, 0.02, ground_points)
                pts = [np.column_stack([ground_xy, ground_z])]
                for o in range(n_obj):
                    w, ln, h = _SIZES[classes[o]]
                    local = rng.uniform(-0.5, 0.5, (points_per_object, 3)) * [ln, w, h]
                    cy, sy = np.cos(yaw[o]), np.sin(yaw[o])
                    p = pos[o] + vel[o] * t
                    xy = local[:, :2] @ np.array([[cy, sy], [-sy, cy]]) + p
                    pts.append(np.column_stack([xy, local[:, 2] - 1.8 + h / 2]))
                pts = np.concatenate(pts)
                arr = np.column_stack([pts, rng.uniform(0, 100, len(pts)),
                                       rng.integers(0, 32, len(pts))]).astype(np.float32)
                rel = f"samples/{tok}.pcd.bin" if k == 0 else f"sweeps/{tok}_{k}.pcd.bin"
                arr.tofile(data / rel)
                sweep_rows.append({"sample_token": tok, "sweep_idx": k,
                                   "sample_data_token": f"{tok}_sd{k}",
                                   "lidar_path": f"data/{rel}", "timestamp_us": int(t * 1e6),
                                   "dt_s": dt, "sweep_to_keyframe": mat16(np.eye(4))})
            sw += sweep_rows
            sm.append({"sample_token": tok, "scene_token": f"scene{sc}",
                       "scene_name": f"toy-{sc:04d}", "split": split,
                       "timestamp_us": int(t_key * 1e6), "frame_idx": f,
                       "prev_token": tokens[f - 1] if f else "",
                       "next_token": tokens[f + 1] if f + 1 < frames else "",
                       "lidar_token": f"{tok}_sd0", "lidar_path": f"data/samples/{tok}.pcd.bin",
                       "ego_x_m": ego_t[0], "ego_y_m": ego_t[1], "ego_z_m": 0.0,
                       "ego_qw": np.cos(ego_yaw / 2), "ego_qx": 0.0, "ego_qy": 0.0,
                       "ego_qz": np.sin(ego_yaw / 2), "ego_yaw_rad": ego_yaw,
                       "lidar_x_m": 0.0, "lidar_y_m": 0.0, "lidar_z_m": 1.8,
                       "lidar_qw": 1.0, "lidar_qx": 0.0, "lidar_qy": 0.0, "lidar_qz": 0.0,
                       "lidar_to_global": mat16(l2g), "num_sweeps": nsweeps,
                       "num_missing_sweeps": 0})
            for o in range(n_obj):
                inst = f"sc{sc}o{o}"
                steps = min(NUM_STEPS, total - f)
                w, ln, h = _SIZES[classes[o]]
                horizon_s = HORIZON_STEPS * KEYFRAME_STEP_S
                p0, p6 = pos[o] + vel[o] * t_key, pos[o] + vel[o] * (t_key + horizon_s)
                sub = motion_subclass((p0[:1], p0[1:], [w], [ln], [yaw[o]]),
                                      (p6[:1], p6[1:], [w], [ln], [yaw[o]]),
                                      vel[o][:1], vel[o][1:], horizon_s)[0]
                category = "vehicle.car" if classes[o] == "car" else "human.pedestrian.adult"
                tr.append({"sample_token": tok, "instance_token": inst,
                           "annotation_token": f"{tok}{inst}", "category": category,
                           "class": classes[o], "num_lidar_pts": points_per_object,
                           "num_radar_pts": 0, "visibility": 4,
                           "ego_dist_m": float(np.hypot(*(pos[o] + vel[o] * t_key))),
                           "steps_available": steps, "annotations_after": total - f - 1,
                           "complete": steps == NUM_STEPS,
                           "subclass": sub if steps == NUM_STEPS else None})
                for st in range(steps):
                    t = t_key + KEYFRAME_STEP_S * st
                    p_local = np.array([*(pos[o] + vel[o] * t), -1.8 + _SIZES[classes[o]][2] / 2,
                                        1.0])
                    p = l2g @ p_local
                    vg = l2g[:3, :3] @ np.array([*vel[o], 0.0])
                    w, ln, h = _SIZES[classes[o]]
                    yaw_g = float(np.arctan2(np.sin(yaw[o] + ego_yaw), np.cos(yaw[o] + ego_yaw)))
                    bx.append({"sample_token": tok, "instance_token": inst, "step": st,
                               "annotation_token": f"{tok}{inst}{st}",
                               "timestamp_us": int(t * 1e6), "x_m": p[0], "y_m": p[1],
                               "z_m": p[2], "w_m": w, "l_m": ln, "h_m": h, "yaw_rad": yaw_g,
                               "vx_mps": vg[0], "vy_mps": vg[1]})
    for name, rows, schema in (("samples", sm, SAMPLES), ("sweeps", sw, SWEEPS),
                               ("gt_tracks", tr, GT_TRACKS), ("gt_boxes", bx, GT_BOXES)):
        write_parquet_atomic(pa.Table.from_pylist(rows, schema=schema), root / name / "toy.parquet")
    write_json_atomic({"dataroot": str(root), "version": "toy", "nsweeps": nsweeps},
                      root / "prepare.json")
    return root
