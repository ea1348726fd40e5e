"""Trajectory-level copy-paste augmentation (FutureDet appendix; GT-sampling of CenterPoint
extended to whole futures).

Database: every training object with a complete future and enough points: its points at the
keyframe (all sweeps; a sweep point of lag τ is taken from the box moved back by v·τ) and
its 7 boxes, all in its source keyframe's LiDAR frame, plus class and motion subclass.
Pasting: per frame, up to `paste_<subclass>` entries of each subclass are drawn, rotated by
a random angle about the sensor (points and all 7 boxes together, so the future moves with
the object), dropped when any of their boxes at any step overlaps a box already in the frame
or pasted before (BEV circle test over all step pairs), and the frame's points inside a
pasted step-0 box are removed. With `on_map` (the map channel on), a pasted car must also
keep its box centre on the drivable-area mask at every step; pedestrians are not checked (the
simulated world's mask is the roadway, and pedestrians walk on the sidewalks). With
`data.paste_level=object` (the standard, object-level sampler) a pasted entry keeps only its
step-0 box: its future steps are NaN, so they have no targets, and only step 0 is tested for
overlap. The database is cached as Parquet in the run folder.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from futuredet.augment import GlobalAug
from futuredet.config import Config, PasteLevel
from futuredet.frames import Frame, load_points
from futuredet.pointcache import PointCache
from pipeline.io import read_table, write_parquet_atomic
from pipeline.progress import progress_bar
from pipeline.schemas import NUM_STEPS, SUBCLASSES, ObjectClass

DB_FILE = "gt_database.parquet"
DB_POINTS_FILE = "gt_database_points.parquet"
_PAD_M = 0.01  # slack of a box's reach (the inside test's rounding)
_CELL_M = 1.0  # cells of the reach pre-filter


@dataclass(frozen=True)
class TrajectoryDB:
    """E entries. boxes (E, 7, 9); labels (E,); subclass (E,) int index into SUBCLASSES;
    points (P, 5) float32 of all entries, entry e owning points[offsets[e]:offsets[e+1]]."""

    boxes: np.ndarray
    labels: np.ndarray
    subclass: np.ndarray
    points: np.ndarray
    offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    def entry_points(self, e: int) -> np.ndarray:
        return self.points[self.offsets[e]:self.offsets[e + 1]]


def points_in_moving_box(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(N,) mask of points (N, 5) inside `box` (9,) moved back by its velocity × point lag."""
    v = np.nan_to_num(box[7:9])
    cx = box[0] - v[0] * points[:, 4]
    cy = box[1] - v[1] * points[:, 4]
    dx, dy = points[:, 0] - cx, points[:, 1] - cy
    c, s = np.cos(box[6]), np.sin(box[6])
    lx, ly = dx * c + dy * s, -dx * s + dy * c
    return ((np.abs(lx) <= box[4] / 2) & (np.abs(ly) <= box[3] / 2)
            & (np.abs(points[:, 2] - box[2]) <= box[5] / 2))


def points_in_moving_boxes(points: np.ndarray, boxes: np.ndarray) -> list[np.ndarray]:
    """Indices (increasing) of the points (N, 5) inside each of `boxes` (M, 9) moved back by
    its velocity × point lag: `flatnonzero(points_in_moving_box(points, boxes[j]))` for each j.
    Only the points in the 1 m cells that some box's reach covers (its half-diagonal plus its
    speed × the largest lag, padded) are tested, with the same arithmetic; the others cannot
    be inside any box."""
    if len(points) == 0 or len(boxes) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(boxes))]
    lag = float(max(points[:, 4].max(), 0.0))
    v = np.nan_to_num(boxes[:, 7:9])
    reach = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4]) + np.hypot(v[:, 0], v[:, 1]) * lag + _PAD_M
    lo = (boxes[:, :2] - reach[:, None]).min(0)
    c0 = np.floor((boxes[:, :2] - reach[:, None] - lo) / _CELL_M).astype(np.int64)
    c1 = np.floor((boxes[:, :2] + reach[:, None] - lo) / _CELL_M).astype(np.int64)
    covered = np.zeros(c1.max(0) + 1, bool)
    for (x0, y0), (x1, y1) in zip(c0.tolist(), c1.tolist()):  # M slices, no point loop
        covered[x0:x1 + 1, y0:y1 + 1] = True
    # floor((p - lo) / cell) is monotone in p: a point within a box's reach falls in its cells
    cell = np.floor((points[:, :2].astype(np.float64) - lo) / _CELL_M).astype(np.int64)
    ok = ((cell >= 0) & (cell < covered.shape)).all(1)
    near = np.flatnonzero(ok)[covered[cell[ok, 0], cell[ok, 1]]]
    sub = points[near]
    return [near[points_in_moving_box(sub, b)] for b in boxes]


def build_database(frames: list[Frame], cfg: Config, progress: bool = False,
                   point_cache: PointCache | None = None) -> TrajectoryDB:
    """Collect the trajectories of `frames` (see the module doc), reading their points
    through `point_cache` when given."""
    boxes, labels, subs, pts = [], [], [], []
    bar = progress_bar(total=len(frames), desc="copy-paste database", unit="frame",
                       disable=not progress)
    for frame in frames:
        bar.update(1)
        ok = [i for i in range(len(frame.labels))
              if frame.num_lidar_pts[i] >= max(cfg.data.min_lidar_pts, cfg.data.paste_min_pts)
              and np.isfinite(frame.boxes[i, :, 0]).all()
              and i < len(frame.subclass) and frame.subclass[i] in SUBCLASSES]
        if not ok:
            continue
        p = point_cache.load(frame, cfg) if point_cache is not None else load_points(frame, cfg)
        for i, inside in zip(ok, points_in_moving_boxes(p, frame.boxes[ok, 0])):
            if not len(inside):
                continue
            boxes.append(frame.boxes[i])
            labels.append(frame.labels[i])
            subs.append(SUBCLASSES.index(frame.subclass[i]))
            pts.append(p[inside])
    bar.close()
    if not boxes:
        return TrajectoryDB(np.zeros((0, NUM_STEPS, 9)), np.zeros(0, np.int64),
                            np.zeros(0, np.int64), np.zeros((0, 5), np.float32), np.zeros(1, np.int64))
    offsets = np.r_[0, np.cumsum([len(q) for q in pts])].astype(np.int64)
    return TrajectoryDB(np.stack(boxes), np.asarray(labels, np.int64), np.asarray(subs, np.int64),
                        np.concatenate(pts).astype(np.float32), offsets)


def save_database(db: TrajectoryDB, folder: Path) -> None:
    n = len(db)
    objects = pa.table({"entry": pa.array(np.arange(n, dtype=np.int64)),
                        "label": pa.array(db.labels), "subclass": pa.array(db.subclass),
                        "boxes": pa.array(list(db.boxes.reshape(n, NUM_STEPS * 9)),
                                          type=pa.list_(pa.float64(), NUM_STEPS * 9)),
                        "points_start": pa.array(db.offsets[:-1]),
                        "points_end": pa.array(db.offsets[1:])})
    cols = ["x_m", "y_m", "z_m", "intensity", "lag_s"]
    points = pa.table({c: pa.array(db.points[:, j]) for j, c in enumerate(cols)})
    write_parquet_atomic(points, Path(folder) / DB_POINTS_FILE)
    write_parquet_atomic(objects, Path(folder) / DB_FILE)


def load_database(folder: Path) -> TrajectoryDB | None:
    folder = Path(folder)
    if not (folder / DB_FILE).exists() or not (folder / DB_POINTS_FILE).exists():
        return None
    o = read_table(folder / DB_FILE, "copy-paste database")
    p = read_table(folder / DB_POINTS_FILE, "copy-paste database points")
    n = o.num_rows
    boxes = np.asarray(o.column("boxes").combine_chunks().flatten().to_numpy(),
                       dtype=np.float64).reshape(n, NUM_STEPS, 9)
    pts = np.stack([p.column(c).to_numpy() for c in p.column_names], 1).astype(np.float32)
    offsets = np.r_[0, o.column("points_end").to_numpy()].astype(np.int64) if n else \
        np.zeros(1, np.int64)
    return TrajectoryDB(boxes, o.column("label").to_numpy().astype(np.int64),
                        o.column("subclass").to_numpy().astype(np.int64), pts, offsets)


def _radius(boxes: np.ndarray) -> np.ndarray:
    return 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])


def paste(points: np.ndarray, boxes: np.ndarray, labels: np.ndarray, db: TrajectoryDB,
          rng: np.random.Generator, cfg: Config, occupied: np.ndarray | None = None,
          on_map: Callable[[np.ndarray], np.ndarray] | None = None):
    """Paste sampled trajectories into one frame.

    points (N, 5), boxes (M, 7, 9), labels (M,); occupied: (Q, 7, 9) boxes that pasted ones
    must avoid (default: `boxes`); on_map: (K, 2) frame x, y → (K,) bool on the drivable
    area, or None (no map). Returns (points, boxes, labels, pasted (P,) DB entries)."""
    d = cfg.data
    caps = (d.paste_static, d.paste_linear, d.paste_nonlinear)
    picks = []
    for sc, cap in enumerate(caps):
        pool = np.flatnonzero(db.subclass == sc)
        if cap > 0 and len(pool):
            picks.append(rng.choice(pool, size=min(cap, len(pool)), replace=False))
    if not picks:
        return points, boxes, labels, np.zeros(0, np.int64)
    cand = np.concatenate(picks)
    rots = rng.uniform(-np.pi, np.pi, len(cand)) if d.paste_rotate else np.zeros(len(cand))
    cand_boxes = np.stack([GlobalAug(rot_rad=float(r)).boxes(db.boxes[e])
                           for e, r in zip(cand, rots)]) if len(cand) else np.zeros((0, NUM_STEPS, 9))
    if d.paste_level is PasteLevel.OBJECT:
        cand_boxes[:, 1:] = np.nan
    occ = boxes if occupied is None else occupied
    occ_flat = occ.reshape(-1, 9)
    occ_flat = occ_flat[np.isfinite(occ_flat[:, 0])]
    # collisions with the frame: any step of a candidate against any step of any box
    cb = cand_boxes.reshape(-1, 9)
    dist = np.linalg.norm(cb[:, None, :2] - occ_flat[None, :, :2], axis=-1)
    hit = (dist < _radius(cb)[:, None] + _radius(occ_flat)[None, :]).any(1)
    ok = ~hit.reshape(len(cand), NUM_STEPS).any(1)
    if on_map is not None and ObjectClass.CAR in d.classes:
        cars = db.labels[cand] == d.classes.index(ObjectClass.CAR)
        centres = cand_boxes[cars, :, :2]
        finite = np.isfinite(centres[..., 0])
        on = np.ones(finite.shape, bool)
        on[finite] = on_map(centres[finite])
        ok[cars] &= on.all(1)
    # collisions among candidates: greedy in draw order (at most ~12 candidates)
    keep = []
    for i in np.flatnonzero(ok):
        if keep:
            a, b = cand_boxes[i], cand_boxes[keep]  # (7, 9), (K, 7, 9)
            dd = np.linalg.norm(a[None, :, None, :2] - b[:, None, :, :2], axis=-1)
            if (dd < _radius(a)[None, :, None] + _radius(b)[:, None, :]).any():
                continue
        keep.append(i)
    if not keep:
        return points, boxes, labels, np.zeros(0, np.int64)
    keep = np.asarray(keep)
    new_pts = [GlobalAug(rot_rad=float(rots[i])).points(db.entry_points(cand[i])) for i in keep]
    # remove scene points inside the pasted objects (at the keyframe and along their sweeps)
    drop = np.zeros(len(points), bool)
    for i in keep:
        drop |= points_in_moving_box(points, cand_boxes[i, 0])
    points = np.concatenate([points[~drop], *new_pts]).astype(np.float32)
    boxes = np.concatenate([boxes, cand_boxes[keep]])
    labels = np.concatenate([labels, db.labels[cand[keep]]])
    return points, boxes, labels, cand[keep]
