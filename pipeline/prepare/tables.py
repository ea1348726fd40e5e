"""`fd prepare`'s table building: the devkit's records of the requested scenes → the four
tables (samples, sweeps, gt_tracks, gt_boxes), vectorised over all annotations and sample_data
records; nothing here writes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.geometry import (
    box_velocity,
    invert_rigid,
    motion_subclass,
    quaternion_matrix,
    rigid,
    yaw_from_quaternion,
)
from pipeline.prepare.config import LIDAR, PrepareConfig
from pipeline.schemas import CATEGORY_TO_CLASS, GT_BOXES, GT_TRACKS, NUM_STEPS, SAMPLES, SWEEPS


def _pose_arrays(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) translations and (N, 4) quaternions (w, x, y, z) of ego_pose/calibrated_sensor."""
    t = np.array([r["translation"] for r in records], dtype=np.float64).reshape(-1, 3)
    q = np.array([r["rotation"] for r in records], dtype=np.float64).reshape(-1, 4)
    return t, q


def _transforms(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    return rigid(quaternion_matrix(q[:, 0], q[:, 1], q[:, 2], q[:, 3]), t)


def _chain(next_idx: np.ndarray, start: np.ndarray, steps: int) -> np.ndarray:
    """(N, steps+1) indices following `next_idx` from `start`; -1 once the chain ends."""
    out = np.full((start.shape[0], steps + 1), -1, dtype=np.int64)
    cur = start.copy()
    out[:, 0] = cur
    for k in range(1, steps + 1):
        cur = np.where(cur >= 0, next_idx[np.maximum(cur, 0)], -1)
        out[:, k] = cur
    return out


def _index(tokens: list[str], refs: list[str]) -> np.ndarray:
    """Position of each ref in tokens (-1 for '' or unknown)."""
    pos = {t: i for i, t in enumerate(tokens)}
    return np.fromiter((pos.get(r, -1) for r in refs), dtype=np.int64, count=len(refs))


@dataclass(frozen=True)
class Tables:
    samples: pa.Table
    sweeps: pa.Table
    gt_tracks: pa.Table
    gt_boxes: pa.Table
    sample_scene: np.ndarray  # scene name per row, for each table
    sweep_scene: np.ndarray
    track_scene: np.ndarray
    box_scene: np.ndarray
    missing_sweeps: int
    first_missing: str | None


def build_tables(nusc, scenes: list[dict], split_label: dict[str, str], config: PrepareConfig,
                 check_files: bool = True) -> Tables:
    """All four tables for `scenes`, vectorised over records. Raises on missing sweep files
    unless `config.allow_missing_sweeps`; a missing keyframe file is always an error."""
    dataroot = Path(config.dataroot)
    scene_tokens = {s["token"]: s["name"] for s in scenes}

    # --- samples of the requested scenes, ordered by scene then time
    samples = [s for s in nusc.sample if s["scene_token"] in scene_tokens]
    samples.sort(key=lambda s: (s["scene_token"], s["timestamp"]))
    n_s = len(samples)
    s_tok = [s["token"] for s in samples]
    s_scene = np.array([scene_tokens[s["scene_token"]] for s in samples], dtype=object)
    s_time = np.array([s["timestamp"] for s in samples], dtype=np.int64)
    frame_idx = np.zeros(n_s, dtype=np.int32)
    if n_s:
        new_scene = np.r_[True, s_scene[1:] != s_scene[:-1]]
        starts = np.flatnonzero(new_scene)
        frame_idx = (np.arange(n_s) - np.repeat(starts, np.diff(np.r_[starts, n_s]))).astype(np.int32)
    sample_pos = {t: i for i, t in enumerate(s_tok)}

    # --- LIDAR_TOP sample_data (all records of these scenes' samples, keyframes and sweeps)
    # the devkit adds `channel` to every sample_data record when it indexes the tables
    lidar_sd = [sd for sd in nusc.sample_data if sd["channel"] == LIDAR and sd["sample_token"] in sample_pos]
    sd_tok = [sd["token"] for sd in lidar_sd]
    sd_prev = _index(sd_tok, [sd["prev"] for sd in lidar_sd])
    sd_time = np.array([sd["timestamp"] for sd in lidar_sd], dtype=np.int64)
    sd_file = [sd["filename"] for sd in lidar_sd]
    ego_t, ego_q = _pose_arrays([nusc.get("ego_pose", sd["ego_pose_token"]) for sd in lidar_sd])
    cs_t, cs_q = _pose_arrays([nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                               for sd in lidar_sd])
    sensor_to_global = _transforms(ego_t, ego_q) @ _transforms(cs_t, cs_q)  # (M, 4, 4)

    key_sd = _index(sd_tok, [s["data"][LIDAR] for s in samples])
    if n_s and (key_sd < 0).any():
        raise FdInputError(f"sample {s_tok[int(np.argmax(key_sd < 0))]} has no {LIDAR} record")

    # --- sweeps: keyframe then `prev` records, up to nsweeps in all
    chain = np.full((n_s, config.nsweeps), -1, dtype=np.int64)
    if n_s:
        chain[:, 0] = key_sd
        for k in range(1, config.nsweeps):
            prev = chain[:, k - 1]
            chain[:, k] = np.where(prev >= 0, sd_prev[np.maximum(prev, 0)], -1)
    rows_s, rows_k = np.nonzero(chain >= 0)
    sd_rows = chain[rows_s, rows_k]
    exists = np.ones(sd_rows.shape[0], dtype=bool)
    if check_files:
        exists = np.fromiter(((dataroot / sd_file[i]).is_file() for i in sd_rows), dtype=bool,
                             count=sd_rows.shape[0])
    key_missing = (~exists) & (rows_k == 0)
    if key_missing.any():
        first = sd_file[sd_rows[np.argmax(key_missing)]]
        raise FdInputError(f"{int(key_missing.sum())} keyframe LiDAR file(s) missing, first: "
                           f"{dataroot / first}")
    missing = ~exists
    n_missing = int(missing.sum())
    first_missing = str(dataroot / sd_file[sd_rows[np.argmax(missing)]]) if n_missing else None
    if n_missing and not config.allow_missing_sweeps:
        raise FdInputError(
            f"{n_missing} sweep file(s) missing, first: {first_missing} "
            f"(use --allow-missing-sweeps to record the sweeps that exist, or --nsweeps 1)")
    keep = exists
    rows_s, rows_k, sd_rows = rows_s[keep], rows_k[keep], sd_rows[keep]
    global_to_key = invert_rigid(sensor_to_global[key_sd])  # (n_s, 4, 4)
    sweep_to_key = global_to_key[rows_s] @ sensor_to_global[sd_rows]
    missing_per_sample = np.bincount(
        np.nonzero(chain >= 0)[0][missing], minlength=n_s).astype(np.int16)
    present_per_sample = np.bincount(rows_s, minlength=n_s).astype(np.int16)

    sweeps = pa.Table.from_pydict({
        "sample_token": pa.array([s_tok[i] for i in rows_s], pa.string()),
        "sweep_idx": pa.array(rows_k.astype(np.int16)),
        "sample_data_token": pa.array([sd_tok[i] for i in sd_rows], pa.string()),
        "lidar_path": pa.array([sd_file[i] for i in sd_rows], pa.string()),
        "timestamp_us": pa.array(sd_time[sd_rows]),
        "dt_s": pa.array(((s_time[rows_s] - sd_time[sd_rows]) * 1e-6).astype(np.float32)),
        "sweep_to_keyframe": _mat_array(sweep_to_key),
    }, schema=SWEEPS)

    e_t, e_q, c_t, c_q = ego_t[key_sd], ego_q[key_sd], cs_t[key_sd], cs_q[key_sd]
    samples_tbl = pa.Table.from_pydict({
        "sample_token": s_tok,
        "scene_token": [s["scene_token"] for s in samples],
        "scene_name": list(s_scene),
        "split": [split_label[n] for n in s_scene],
        "timestamp_us": s_time,
        "frame_idx": frame_idx,
        "prev_token": [s["prev"] or None for s in samples],
        "next_token": [s["next"] or None for s in samples],
        "lidar_token": [sd_tok[i] for i in key_sd],
        "lidar_path": [sd_file[i] for i in key_sd],
        "ego_x_m": e_t[:, 0], "ego_y_m": e_t[:, 1], "ego_z_m": e_t[:, 2],
        "ego_qw": e_q[:, 0], "ego_qx": e_q[:, 1], "ego_qy": e_q[:, 2], "ego_qz": e_q[:, 3],
        "ego_yaw_rad": yaw_from_quaternion(e_q[:, 0], e_q[:, 1], e_q[:, 2], e_q[:, 3]),
        "lidar_x_m": c_t[:, 0], "lidar_y_m": c_t[:, 1], "lidar_z_m": c_t[:, 2],
        "lidar_qw": c_q[:, 0], "lidar_qx": c_q[:, 1], "lidar_qy": c_q[:, 2], "lidar_qz": c_q[:, 3],
        "lidar_to_global": _mat_array(sensor_to_global[key_sd]),
        "num_sweeps": present_per_sample,
        "num_missing_sweeps": missing_per_sample,
    }, schema=SAMPLES)

    tracks, boxes, t_scene, b_scene = _build_gt(nusc, samples, sample_pos, s_scene, s_time,
                                                frame_idx, e_t, config)
    return Tables(samples_tbl, sweeps, tracks, boxes, s_scene, s_scene[rows_s], t_scene, b_scene,
                   n_missing, first_missing)


def _mat_array(mats: np.ndarray) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(mats, dtype=np.float64).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, 16).cast(pa.list_(pa.float64(), 16))


def _build_gt(nusc, samples, sample_pos, s_scene, s_time, frame_idx, ego_t, config):
    """gt_tracks and gt_boxes for every annotation of the requested classes."""
    wanted = {cat for cat, cls in CATEGORY_TO_CLASS.items() if cls in config.classes}
    # every annotation of these samples (any class: chains pass through them all)
    anns = [a for a in nusc.sample_annotation if a["sample_token"] in sample_pos]
    n_a = len(anns)
    a_tok = [a["token"] for a in anns]
    a_next = _index(a_tok, [a["next"] for a in anns])
    a_prev = _index(a_tok, [a["prev"] for a in anns])
    a_sample = np.fromiter((sample_pos[a["sample_token"]] for a in anns), dtype=np.int64, count=n_a)
    xyz = np.array([a["translation"] for a in anns], dtype=np.float64).reshape(-1, 3)
    wlh = np.array([a["size"] for a in anns], dtype=np.float64).reshape(-1, 3)
    quat = np.array([a["rotation"] for a in anns], dtype=np.float64).reshape(-1, 4)
    yaw = yaw_from_quaternion(quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3])
    t_s = s_time[a_sample] * 1e-6 if n_a else np.zeros(0)

    vel = box_velocity(xyz[:, :2], t_s, a_prev, a_next)

    sel = np.flatnonzero(np.fromiter((a["category_name"] in wanted for a in anns), bool, n_a)) \
        if n_a else np.zeros(0, dtype=np.int64)
    steps = _chain(a_next, sel, NUM_STEPS - 1)  # (N, 7)
    # a step counts only on the keyframe exactly k frames later (a gap ends the trajectory)
    base_frame = frame_idx[a_sample[sel]]
    frames = np.where(steps >= 0, frame_idx[a_sample[np.maximum(steps, 0)]], -1)
    same_scene = np.where(steps >= 0, s_scene[a_sample[np.maximum(steps, 0)]] ==
                          s_scene[a_sample[sel]][:, None], False)
    ok = (steps >= 0) & (frames == base_frame[:, None] + np.arange(NUM_STEPS)) & same_scene
    steps_available = np.cumprod(ok, axis=1).sum(axis=1).astype(np.int8)
    complete = steps_available == NUM_STEPS

    # uncapped number of later annotations
    after = np.zeros(n_a, dtype=np.int16)
    cur = a_next.copy()
    alive = cur >= 0
    while alive.any():
        after += alive
        cur = np.where(alive, a_next[np.maximum(cur, 0)], -1)
        alive = cur >= 0

    sub = np.full(sel.shape[0], None, dtype=object)
    if complete.any():
        c = np.flatnonzero(complete)
        i0, i6 = sel[c], steps[c, NUM_STEPS - 1]
        first_box = (xyz[i0, 0], xyz[i0, 1], wlh[i0, 0], wlh[i0, 1], yaw[i0])
        last_box = (xyz[i6, 0], xyz[i6, 1], wlh[i6, 0], wlh[i6, 1], yaw[i6])
        sub[c] = motion_subclass(first_box, last_box, vel[i0, 0], vel[i0, 1], t_s[i6] - t_s[i0])

    samp = a_sample[sel]
    ego_dist = np.hypot(xyz[sel, 0] - ego_t[samp, 0], xyz[sel, 1] - ego_t[samp, 1])
    cls = {cat: c.value for cat, c in CATEGORY_TO_CLASS.items()}
    tracks = pa.Table.from_pydict({
        "sample_token": [samples[i]["token"] for i in samp],
        "instance_token": [anns[i]["instance_token"] for i in sel],
        "annotation_token": [a_tok[i] for i in sel],
        "category": [anns[i]["category_name"] for i in sel],
        "class": [cls[anns[i]["category_name"]] for i in sel],
        "num_lidar_pts": np.array([anns[i]["num_lidar_pts"] for i in sel], dtype=np.int32),
        "num_radar_pts": np.array([anns[i]["num_radar_pts"] for i in sel], dtype=np.int32),
        "visibility": np.array([int(anns[i]["visibility_token"] or 0) for i in sel], dtype=np.int8),
        "ego_dist_m": ego_dist,
        "steps_available": steps_available,
        "annotations_after": after[sel],
        "complete": complete,
        "subclass": pa.array(list(sub), pa.string()),
    }, schema=GT_TRACKS)

    r, k = np.nonzero(np.arange(NUM_STEPS)[None, :] < steps_available[:, None])
    idx = steps[r, k]
    vx, vy = vel[idx, 0], vel[idx, 1]
    boxes = pa.Table.from_pydict({
        "sample_token": [samples[i]["token"] for i in samp[r]],
        "instance_token": [anns[i]["instance_token"] for i in sel[r]],
        "step": k.astype(np.int8),
        "annotation_token": [a_tok[i] for i in idx],
        "timestamp_us": s_time[a_sample[idx]],
        "x_m": xyz[idx, 0], "y_m": xyz[idx, 1], "z_m": xyz[idx, 2],
        "w_m": wlh[idx, 0], "l_m": wlh[idx, 1], "h_m": wlh[idx, 2], "yaw_rad": yaw[idx],
        "vx_mps": pa.array(vx, mask=np.isnan(vx)), "vy_mps": pa.array(vy, mask=np.isnan(vy)),
    }, schema=GT_BOXES)
    return tracks, boxes, s_scene[samp], s_scene[samp[r]]

