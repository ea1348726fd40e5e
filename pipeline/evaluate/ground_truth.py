"""The evaluator's view of a workspace: its keyframes and ground-truth trajectories."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import FdInputError
from pipeline.evaluate.arrays import f64
from pipeline.geometry import subclass_codes
from pipeline.keyframes import keyframe_offsets, next_indices
from pipeline.schemas import GT_BOXES, GT_TRACKS, HORIZON_STEPS, SUBCLASSES, conform
from pipeline.workspace import Workspace

GT_TABLES = ("samples", "gt_tracks", "gt_boxes")


@dataclass(frozen=True)
class Samples:
    """The keyframes of a workspace: S samples."""

    tokens: np.ndarray  # (S,) object
    split: np.ndarray  # (S,) object
    ego_xy: np.ndarray  # (S, 2) global ego position, m
    timestamp_us: np.ndarray  # (S,) int64
    next_idx: np.ndarray  # (S,) index of the next keyframe, −1 at the end of a scene
    scene: np.ndarray | None = None  # (S,) object scene_token (None: the table has none)

    @classmethod
    def from_table(cls, samples: pa.Table) -> Samples:
        for col in ("sample_token", "split", "ego_x_m", "ego_y_m", "timestamp_us", "next_token"):
            if col not in samples.column_names:
                raise FdInputError(f"samples: missing column {col}")
        tokens = np.asarray(samples.column("sample_token").to_pylist(), dtype=object)
        if len(set(tokens.tolist())) != len(tokens):
            raise FdInputError("samples: duplicate sample_token")
        return cls(tokens=tokens,
                   split=np.asarray(samples.column("split").to_pylist(), dtype=object),
                   ego_xy=np.stack([f64(samples, "ego_x_m"), f64(samples, "ego_y_m")], -1),
                   timestamp_us=np.asarray(samples.column("timestamp_us").to_numpy(), np.int64),
                   next_idx=next_indices(tokens, samples.column("next_token").to_pylist()),
                   scene=np.asarray(samples.column("scene_token").to_pylist(), dtype=object)
                   if "scene_token" in samples.column_names else None)

    def horizon_dt_s(self, idx: np.ndarray, steps: int) -> np.ndarray:
        """(n,) seconds from samples `idx` to the keyframe `steps` later (pipeline.keyframes)."""
        return keyframe_offsets(self.next_idx, self.timestamp_us, steps)[0][idx, steps]


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth trajectories, one per object per keyframe (N tracks, 7 steps)."""

    samples: Samples
    sample_idx: np.ndarray  # (N,) int64 into samples
    cls: np.ndarray  # (N,) object: car | pedestrian
    instance_token: np.ndarray  # (N,) object
    boxes: np.ndarray  # (N, 7, 5) x, y, w, l, yaw per step; NaN where absent
    velocity0: np.ndarray  # (N, 2) step-0 velocity, NaN where unknown
    timestamp_us: np.ndarray  # (N, 7) int64, 0 where absent
    num_points: np.ndarray  # (N,) lidar + radar points
    ego_dist_m: np.ndarray  # (N,)
    steps_available: np.ndarray  # (N,)
    annotations_after: np.ndarray  # (N,)
    subclass_6: np.ndarray  # (N,) object: prepared subclass at the full horizon, None if absent

    @classmethod
    def from_tables(cls, samples: pa.Table, gt_tracks: pa.Table, gt_boxes: pa.Table) -> GroundTruth:
        """Build from the `samples`, `gt_tracks` and `gt_boxes` tables (schemas.py)."""
        s = Samples.from_table(samples)
        tracks = conform(gt_tracks, GT_TRACKS, "gt_tracks")
        boxes = conform(gt_boxes, GT_BOXES, "gt_boxes")
        pos = {t: i for i, t in enumerate(s.tokens)}
        t_tok = tracks.column("sample_token").to_pylist()
        sample_idx = np.array([pos.get(t, -1) for t in t_tok], np.int64)
        if (sample_idx < 0).any():
            raise FdInputError("gt_tracks: sample_token not in samples "
                               f"(e.g. {t_tok[int(np.flatnonzero(sample_idx < 0)[0])]})")
        n = tracks.num_rows
        key_t = pc.binary_join_element_wise(tracks.column("sample_token"),
                                            tracks.column("instance_token"), "|")
        key_b = pc.binary_join_element_wise(boxes.column("sample_token"),
                                            boxes.column("instance_token"), "|")
        codes = pc.dictionary_encode(pa.chunked_array(key_t.chunks + key_b.chunks)
                                     .combine_chunks()).indices.to_numpy()
        code_t, code_b = codes[:n], codes[n:]
        row_of = np.full(int(codes.max()) + 1 if codes.size else 0, -1, np.int64)
        row_of[code_t] = np.arange(n)
        if len(np.unique(code_t)) != n:
            raise FdInputError("gt_tracks: duplicate (sample_token, instance_token)")
        brow = row_of[code_b]
        step = boxes.column("step").to_numpy().astype(np.int64)
        ok = (brow >= 0) & (step >= 0) & (step <= HORIZON_STEPS)
        brow, step = brow[ok], step[ok]
        arr = np.full((n, HORIZON_STEPS + 1, 5), np.nan)
        for j, c in enumerate(("x_m", "y_m", "w_m", "l_m", "yaw_rad")):
            arr[brow, step, j] = f64(boxes, c)[ok]
        ts = np.zeros((n, HORIZON_STEPS + 1), np.int64)
        ts[brow, step] = boxes.column("timestamp_us").to_numpy()[ok]
        vel = np.full((n, 2), np.nan)
        z = step == 0
        vel[brow[z], 0] = f64(boxes, "vx_mps")[ok][z]
        vel[brow[z], 1] = f64(boxes, "vy_mps")[ok][z]

        def ints(name: str) -> np.ndarray:
            return tracks.column(name).to_numpy(zero_copy_only=False).astype(np.int64)

        return cls(samples=s, sample_idx=sample_idx,
                   cls=np.asarray(tracks.column("class").to_pylist(), dtype=object),
                   instance_token=np.asarray(tracks.column("instance_token").to_pylist(), object),
                   boxes=arr, velocity0=vel, timestamp_us=ts,
                   num_points=ints("num_lidar_pts") + ints("num_radar_pts"),
                   ego_dist_m=f64(tracks, "ego_dist_m"),
                   steps_available=ints("steps_available"),
                   annotations_after=ints("annotations_after"),
                   subclass_6=np.asarray(tracks.column("subclass").to_pylist(), dtype=object))

    @classmethod
    def from_workspace(cls, data: Path) -> GroundTruth:
        """Read the `samples`, `gt_tracks` and `gt_boxes` tables of workspace `data`."""
        ws = Workspace(Path(data))
        for name in GT_TABLES:
            if not ws.table_path(name).exists():
                raise FdInputError(f"workspace {data} lacks table {name}; run `fd prepare` first")
        return cls.from_tables(*(ws.read(name) for name in GT_TABLES))

    @cached_property
    def instance_codes(self) -> tuple[np.ndarray, np.ndarray]:
        """((N,) int32 index of each track's instance into the unique tokens, (I,) the unique
        instance tokens, sorted)."""
        names, inverse = np.unique(self.instance_token.astype(str), return_inverse=True)
        return inverse.astype(np.int32), names

    def subclass_codes(self, horizon: int) -> np.ndarray:
        """(N,) int8 motion subclass code (index into SUBCLASSES) of each trajectory at
        `horizon` steps; −1 where it ends earlier or horizon is 0. At the full horizon the
        prepared `subclass` column is used where set (docs/metric.md "Motion subclass")."""
        out = np.full(self.cls.shape[0], -1, np.int8)
        if horizon == 0:
            return out
        have = self.steps_available > horizon
        if horizon == HORIZON_STEPS:
            pre = np.array([v is not None for v in self.subclass_6], bool)
            out[pre] = _codes(self.subclass_6[pre])
            have &= ~pre
        i = np.flatnonzero(have)
        if i.size:
            dt = (self.timestamp_us[i, horizon] - self.timestamp_us[i, 0]) * 1e-6
            out[i] = subclass_codes(self.boxes[i, 0], self.boxes[i, horizon], self.velocity0[i],
                                    dt)
        return out

    def subclass(self, horizon: int) -> np.ndarray:
        """(N,) object subclass names of `subclass_codes(horizon)`, None where −1."""
        return np.asarray(SUBCLASSES + (None,), dtype=object)[self.subclass_codes(horizon)]


def _codes(names: np.ndarray) -> np.ndarray:
    """(N,) object subclass names → int8 codes, −1 for anything else."""
    out = np.full(len(names), -1, np.int8)
    for i, sc in enumerate(SUBCLASSES):
        out[names == sc] = i
    return out
