"""Frames for the learned models: accumulated LiDAR sweeps in the keyframe LiDAR frame and the
ground-truth boxes of steps 0 … 6 in that frame, read from a prepared workspace.

Box arrays are (…, 9) float: x, y, z (centre, m), w, l, h (m), yaw (rad), vx, vy (m/s); NaN
marks a missing box (step beyond the annotation chain) or a missing velocity.
Point arrays are (N, 5) float32: x, y, z (m), intensity, time lag (s, ≥ 0).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from futuredet.config import Config
from futuredet.maps import sample_map_files
from pipeline.errors import FdInputError
from pipeline.geometry import invert_rigid
from pipeline.schemas import NUM_STEPS, mat44
from pipeline.workspace import Workspace

# the table columns of the 9 box entries, in array order
BOX_COLUMNS = ("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad", "vx_mps", "vy_mps")


@dataclass(frozen=True)
class Frame:
    """One keyframe: its sweeps (keyframe first) and its ground truth in the keyframe frame."""

    sample_token: str
    lidar_to_global: np.ndarray  # (4, 4) keyframe LiDAR frame → global
    paths: tuple[Path, ...]  # point files, keyframe first
    sweep_to_keyframe: np.ndarray  # (n, 4, 4)
    dt_s: np.ndarray  # (n,) time lag of each file, 0 for the keyframe
    boxes: np.ndarray  # (M, NUM_STEPS, 9) float64 in the keyframe LiDAR frame
    labels: np.ndarray  # (M,) int64 index into cfg.data.classes
    num_lidar_pts: np.ndarray  # (M,) int64 at step 0
    instance_tokens: tuple[str, ...]
    subclass: tuple[str | None, ...] = ()  # prepared motion subclass (None: incomplete future)
    map_file: Path | None = None  # its scene's map PNG (with model.map_channel, else None)


# --- geometry -------------------------------------------------------------------------------

def transform_boxes(boxes: np.ndarray, mat: np.ndarray) -> np.ndarray:
    """Apply rigid (N, 4, 4) transforms (or one (4, 4)) to (N, 9) boxes: centres by the full
    transform, yaw by the rotation's heading change, velocities by the rotation."""
    boxes = np.asarray(boxes, dtype=np.float64)
    mat = np.broadcast_to(np.asarray(mat, dtype=np.float64), (len(boxes), 4, 4))
    rot, t = mat[:, :3, :3], mat[:, :3, 3]
    out = boxes.copy()
    out[:, 0:3] = np.einsum("nij,nj->ni", rot, boxes[:, 0:3]) + t
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]), np.zeros(len(boxes))], -1)
    h = np.einsum("nij,nj->ni", rot, heading)
    out[:, 6] = np.arctan2(h[:, 1], h[:, 0])
    vel = np.stack([boxes[:, 7], boxes[:, 8], np.zeros(len(boxes))], -1)
    out[:, 7:9] = np.einsum("nij,nj->ni", rot, vel)[:, :2]
    return out


# --- loading --------------------------------------------------------------------------------

def _col(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False)


def load_frames(ws: Workspace, cfg: Config, split: str | None) -> list[Frame]:
    """Frames of `split` (all samples when None), ordered by scene and frame index.

    Raises FdInputError for an empty split or missing point files (sweeps: unless
    `cfg.data.allow_missing_sweeps`), or, with `cfg.model.map_channel`, a missing map."""
    ws.require_dataset()
    dataroot = ws.dataroot
    samples = ws.read("samples")
    if split is not None:
        splits = sorted(set(_col(samples, "split").tolist()))
        samples = samples.filter(pc.equal(samples.column("split"), split))
        if samples.num_rows == 0:
            raise FdInputError(ws.missing_split(split, splits))
    order = np.lexsort((_col(samples, "frame_idx"), _col(samples, "scene_name").astype(str)))
    samples = samples.take(pa.array(order))
    tokens = _col(samples, "sample_token").astype(str)
    index = {t: i for i, t in enumerate(tokens)}
    l2g = mat44(samples.column("lidar_to_global"))

    # sweeps 1 … nsweeps-1 per sample (the keyframe file comes from samples.lidar_path)
    n = len(tokens)
    paths: list[list[Path]] = [[dataroot / p] for p in _col(samples, "lidar_path").astype(str)]
    mats: list[list[np.ndarray]] = [[np.eye(4)] for _ in range(n)]
    dts: list[list[float]] = [[0.0] for _ in range(n)]
    nsweeps = cfg.data.nsweeps
    if nsweeps > 1:
        sw = ws.read("sweeps")
        sw = sw.filter(pc.and_(pc.greater(sw.column("sweep_idx"), 0),
                               pc.less(sw.column("sweep_idx"), nsweeps)))
        sw_tok = _col(sw, "sample_token").astype(str)
        keep = np.array([t in index for t in sw_tok], dtype=bool)
        sw = sw.filter(pa.array(keep))
        sw_tok = sw_tok[keep]
        sw_idx = _col(sw, "sweep_idx").astype(np.int64)
        sw_mat = mat44(sw.column("sweep_to_keyframe"))
        sw_dt = _col(sw, "dt_s").astype(np.float64)
        sw_path = _col(sw, "lidar_path").astype(str)
        missing = []
        for j in np.lexsort((sw_idx, [index[t] for t in sw_tok])):
            p = dataroot / sw_path[j]
            if not os.path.exists(p):
                missing.append(p)
                continue
            i = index[sw_tok[j]]
            paths[i].append(p)
            mats[i].append(sw_mat[j])
            dts[i].append(float(sw_dt[j]))
        found = sum(len(p) - 1 for p in paths)
        if missing and not cfg.data.allow_missing_sweeps:
            raise FdInputError(
                f"{len(missing)} of {len(missing) + found} sweep files are missing "
                f"(e.g. {missing[0]}); pass --set allow_missing_sweeps=true to proceed with fewer "
                "sweeps, or --set nsweeps=1")
    for i, p in enumerate(paths):
        if not os.path.exists(p[0]):
            raise FdInputError(f"keyframe point file missing: {p[0]} (sample {tokens[i]})")

    boxes, labels, npts, inst, sub = _load_boxes(ws, cfg, index, l2g)
    maps = sample_map_files(ws, _col(samples, "scene_token").astype(str), cfg.grid) \
        if cfg.model.map_channel else [None] * n
    return [
        Frame(sample_token=tokens[i], lidar_to_global=l2g[i], paths=tuple(paths[i]),
              sweep_to_keyframe=np.stack(mats[i]), dt_s=np.asarray(dts[i]),
              boxes=boxes[i], labels=labels[i], num_lidar_pts=npts[i],
              instance_tokens=inst[i], subclass=sub[i], map_file=maps[i])
        for i in range(n)
    ]


def _load_boxes(ws: Workspace, cfg: Config, index: dict[str, int], l2g: np.ndarray):
    """Per sample: (M, NUM_STEPS, 9) boxes in its keyframe LiDAR frame, labels, points, ids."""
    n = len(index)
    class_names = [c.value for c in cfg.data.classes]
    tracks = ws.read("gt_tracks")
    tracks = tracks.filter(pc.is_in(tracks.column("class"), pa.array(class_names)))
    t_tok = _col(tracks, "sample_token").astype(str)
    keep = np.array([t in index for t in t_tok], dtype=bool)
    tracks = tracks.filter(pa.array(keep))
    t_sample = np.array([index[t] for t in t_tok[keep]], dtype=np.int64)
    t_inst = _col(tracks, "instance_token").astype(str)
    t_label = np.array([class_names.index(c) for c in _col(tracks, "class").astype(str)],
                       dtype=np.int64)
    t_pts = np.nan_to_num(_col(tracks, "num_lidar_pts").astype(np.float64)).astype(np.int64)
    t_key = np.char.add(np.char.add(t_tok[keep].astype(str), "/"), t_inst)
    t_sub = np.asarray(tracks.column("subclass").to_pylist(), dtype=object)

    gb = ws.read("gt_boxes")
    b_key = np.char.add(np.char.add(_col(gb, "sample_token").astype(str), "/"),
                        _col(gb, "instance_token").astype(str))
    order = np.argsort(t_key)
    pos = np.searchsorted(t_key[order], b_key)
    if len(order):
        pos = np.clip(pos, 0, len(order) - 1)
        ok = t_key[order][pos] == b_key
    else:
        ok = np.zeros(len(b_key), dtype=bool)
    b_track = order[pos[ok]]
    step = _col(gb, "step").astype(np.int64)[ok]
    in_range = (step >= 0) & (step < NUM_STEPS)
    b_track, step = b_track[in_range], step[in_range]
    raw = np.stack([np.asarray(gb.column(c).to_numpy(zero_copy_only=False), dtype=np.float64)
                    for c in BOX_COLUMNS], -1)[ok][in_range]
    g2l = invert_rigid(l2g)
    local = transform_boxes(raw, g2l[t_sample[b_track]])
    all_boxes = np.full((len(t_key), NUM_STEPS, 9), np.nan)
    all_boxes[b_track, step] = local
    all_boxes[~np.isfinite(all_boxes[:, 0, 0])] = np.nan  # a track needs its step-0 box

    by_sample = np.argsort(t_sample, kind="stable")
    bounds = np.searchsorted(t_sample[by_sample], np.arange(n + 1))
    out_b, out_l, out_p, out_i, out_s = [], [], [], [], []
    for i in range(n):
        sel = by_sample[bounds[i]:bounds[i + 1]]
        sel = sel[np.isfinite(all_boxes[sel, 0, 0])]
        out_b.append(all_boxes[sel])
        out_l.append(t_label[sel])
        out_p.append(t_pts[sel])
        out_i.append(tuple(t_inst[sel].tolist()))
        out_s.append(tuple(t_sub[sel].tolist()))
    return out_b, out_l, out_p, out_i, out_s


def load_points(frame: Frame, cfg: Config) -> np.ndarray:
    """The frame's sweeps accumulated in the keyframe LiDAR frame: (N, 5) float32
    x, y, z, intensity, lag (s)."""
    chunks = []
    for path, mat, dt in zip(frame.paths, frame.sweep_to_keyframe, frame.dt_s):
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % 5:
            raise FdInputError(f"point file {path} is not float32 × 5")
        pts = raw.reshape(-1, 5)
        if cfg.data.remove_close_m > 0:
            far = (np.abs(pts[:, 0]) >= cfg.data.remove_close_m) | (
                np.abs(pts[:, 1]) >= cfg.data.remove_close_m)
            pts = pts[far]
        out = np.empty((len(pts), 5), dtype=np.float32)
        m = mat.astype(np.float32)
        out[:, :3] = pts[:, :3] @ m[:3, :3].T + m[:3, 3]
        out[:, 3] = pts[:, 3]
        out[:, 4] = dt
        chunks.append(out)
    return np.concatenate(chunks) if chunks else np.zeros((0, 5), np.float32)
