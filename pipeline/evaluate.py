"""Forecasting AP and friends (paper §3 and appendix; BRIEF §4): `fd evaluate`.

Pipeline: ground truth and predictions → per (method, class) greedy current-frame matching
in descending detection score (vectorised over samples, one "round" per score rank) → top-K
hypothesis choice → AP_det / AP_f / ADE / FDE / MR per threshold, K and motion subclass.

Conventions
- AP is nuScenes detection AP: precision linearly interpolated (np.interp, as nuscenes-devkit)
  at 101 recall points, mean of max(p − min_precision, 0) over recall > min_recall, divided by
  1 − min_precision. Predictions with exactly equal scores form one operating point (so AP
  does not depend on row order; identical to nuscenes-devkit whenever scores are distinct).
- Matching: a detection takes the nearest not-yet-taken GT of its class in its sample by BEV
  centre distance at step 0, when that distance is strictly below the current threshold.
  Greedy order: detection score descending, then detection_id ascending.
- A detection is the set of its hypotheses; hypotheses are ranked by forecast_score descending
  (then hypothesis ascending). The rank-0 hypothesis gives the detection's step-0 box, score
  and (for false positives) its motion subclass.
- ADE is the mean centre distance over steps 0 … horizon; FDE the distance at the horizon.
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import FdInputError
from pipeline.geometry import boxes_overlap, subclass_codes
from pipeline.schemas import (
    DETECTIONS,
    HORIZON_STEPS,
    MATCHES,
    METRICS,
    PREDICTIONS,
    SUBCLASSES,
    ObjectClass,
    conform,
)

ALL, MEAN = "all", "mean"
NOMINAL_STEP_S = 0.5  # keyframes at 2 Hz; used where the sample chain has no later keyframe


class Profile(str, enum.Enum):
    """`paper`: the paper's protocol. `reference`: the public reference code's deviations."""

    PAPER = "paper"
    REFERENCE = "reference"


class IncompleteFuture(str, enum.Enum):
    """What happens to GT whose future is shorter than the horizon."""

    IGNORE = "ignore"  # matchable, but a prediction matched to it is neither TP nor FP
    DROP = "drop"  # removed before matching (a prediction on it becomes a false positive)


class TopKRule(str, enum.Enum):
    """How K hypotheses of one detection are reduced to the one that is evaluated."""

    BEST_FDE_AFTER_MATCH = "best_fde_after_match"  # paper: match at t, then min FDE of top K
    REFERENCE_GATED = "reference_gated"  # reference: choose before matching, gated (BRIEF §4)


@dataclass(frozen=True)
class ClassConfig:
    """Thresholds of one class. Current threshold i is paired with final threshold i."""

    name: ObjectClass
    current_thresholds_m: tuple[float, ...]
    final_thresholds_m: tuple[float, ...]
    range_m: float  # GT / predictions at ≥ this BEV distance from the ego are dropped
    topk_gate_current_m: float  # reference profile's K > 1 gate (current frame)
    topk_gate_final_m: float  # reference profile's K > 1 gate (final step)


@dataclass(frozen=True)
class EvalConfig:
    """Resolved evaluation settings (saved beside every result)."""

    profile: Profile
    classes: tuple[ClassConfig, ...]
    ks: tuple[int, ...] = (1, 5)
    horizon_steps: int = HORIZON_STEPS
    incomplete_future: IncompleteFuture = IncompleteFuture.IGNORE
    # reference: a GT counts only with this many later annotations (t + horizon + 1)
    min_annotations_after: int = 0
    topk_rule: TopKRule = TopKRule.BEST_FDE_AFTER_MATCH
    max_boxes_per_sample: int = 500
    min_recall: float = 0.1
    min_precision: float = 0.1
    recall_points: int = 101
    miss_threshold_m: float = 2.0
    displacement_recalls: tuple[float, ...] = (0.6, 0.9)
    min_points: int = 1  # GT with fewer lidar + radar points is dropped

    def class_config(self, name: str) -> ClassConfig:
        for c in self.classes:
            if c.name.value == name:
                return c
        raise KeyError(name)


_CAR = {"current": (0.5, 1.0, 2.0, 4.0), "final": (1.0, 2.0, 4.0, 8.0), "range": 50.0}
_PED_PAPER = {"current": (0.125, 0.25, 0.5, 1.0), "final": (0.25, 0.5, 1.0, 2.0), "range": 40.0}
_PED_REFERENCE = {"current": (0.5, 1.0, 2.0, 4.0), "final": (0.25, 0.5, 1.0, 2.0), "range": 40.0}


def make_config(profile: Profile | str = Profile.PAPER,
                classes: Sequence[str] = ("car", "pedestrian"),
                ks: Sequence[int] = (1, 5), horizon_steps: int = HORIZON_STEPS) -> EvalConfig:
    """The frozen config of a profile. Raises FdInputError for unknown names or bad values."""
    try:
        profile = Profile(profile)
    except ValueError as exc:
        raise FdInputError(f"unknown profile {profile!r}; known: paper, reference") from exc
    if not 0 <= horizon_steps <= HORIZON_STEPS:
        raise FdInputError(f"--horizon-steps must be in 0..{HORIZON_STEPS}, got {horizon_steps}")
    ks = tuple(sorted({int(k) for k in ks}))
    if not ks or ks[0] < 1:
        raise FdInputError(f"--k values must be ≥ 1, got {list(ks)}")
    names = []
    for c in classes:
        try:
            names.append(ObjectClass(c))
        except ValueError as exc:
            raise FdInputError(f"unknown class {c!r}; known: "
                               f"{', '.join(o.value for o in ObjectClass)}") from exc
    if not names:
        raise FdInputError("no class to evaluate")
    out = []
    for name in dict.fromkeys(names):
        if name is ObjectClass.CAR:
            spec = _CAR
        else:
            spec = _PED_PAPER if profile is Profile.PAPER else _PED_REFERENCE
        out.append(ClassConfig(name, spec["current"], spec["final"], spec["range"],
                               topk_gate_current_m=spec["current"][0],
                               topk_gate_final_m=spec["final"][0]))
    if profile is Profile.PAPER:
        return EvalConfig(profile, tuple(out), ks, horizon_steps)
    return EvalConfig(profile, tuple(out), ks, horizon_steps,
                      incomplete_future=IncompleteFuture.DROP,
                      min_annotations_after=horizon_steps + 1 if horizon_steps > 0 else 0,
                      topk_rule=TopKRule.REFERENCE_GATED)


# ----------------------------------------------------------------------------- geometry


def subclass_of(first: np.ndarray, last: np.ndarray, v: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """As `subclass_codes`, as an (N,) object array of subclass names."""
    return np.asarray(SUBCLASSES, dtype=object)[subclass_codes(first, last, v, dt_s)]


def to_codes(names: np.ndarray) -> np.ndarray:
    """(N,) object subclass names (None allowed) → int8 codes, −1 for None."""
    out = np.full(len(names), -1, np.int8)
    for i, sc in enumerate(SUBCLASSES):
        out[names == sc] = i
    return out


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Samples:
    """The keyframes of a workspace: S samples."""

    tokens: np.ndarray  # (S,) object
    split: np.ndarray  # (S,) object
    ego_xy: np.ndarray  # (S, 2) global ego position, m
    timestamp_us: np.ndarray  # (S,) int64
    next_idx: np.ndarray  # (S,) index of the next keyframe, −1 at the end of a scene

    @classmethod
    def from_table(cls, samples: pa.Table) -> Samples:
        for col in ("sample_token", "split", "ego_x_m", "ego_y_m", "timestamp_us", "next_token"):
            if col not in samples.column_names:
                raise FdInputError(f"samples: missing column {col}")
        tokens = np.asarray(samples.column("sample_token").to_pylist(), dtype=object)
        pos = {t: i for i, t in enumerate(tokens)}
        if len(pos) != len(tokens):
            raise FdInputError("samples: duplicate sample_token")
        nxt = samples.column("next_token").to_pylist()
        return cls(tokens=tokens,
                   split=np.asarray(samples.column("split").to_pylist(), dtype=object),
                   ego_xy=np.stack([_f64(samples, "ego_x_m"), _f64(samples, "ego_y_m")], -1),
                   timestamp_us=np.asarray(samples.column("timestamp_us").to_numpy(), np.int64),
                   next_idx=np.array([pos.get(t, -1) if t else -1 for t in nxt], np.int64))

    def horizon_dt_s(self, idx: np.ndarray, steps: int) -> np.ndarray:
        """Seconds from sample idx to the keyframe `steps` later (nominal 0.5 s/step if absent)."""
        cur = np.asarray(idx, np.int64)
        for _ in range(steps):
            cur = np.where(cur >= 0, self.next_idx[np.maximum(cur, 0)], -1)
        dt = (self.timestamp_us[np.maximum(cur, 0)] - self.timestamp_us[idx]) * 1e-6
        return np.where(cur >= 0, dt, NOMINAL_STEP_S * steps)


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
        from pipeline.schemas import GT_BOXES, GT_TRACKS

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
            arr[brow, step, j] = _f64(boxes, c)[ok]
        ts = np.zeros((n, HORIZON_STEPS + 1), np.int64)
        ts[brow, step] = boxes.column("timestamp_us").to_numpy()[ok]
        vel = np.full((n, 2), np.nan)
        z = step == 0
        vel[brow[z], 0] = _f64(boxes, "vx_mps")[ok][z]
        vel[brow[z], 1] = _f64(boxes, "vy_mps")[ok][z]
        return cls(samples=s, sample_idx=sample_idx,
                   cls=np.asarray(tracks.column("class").to_pylist(), dtype=object),
                   instance_token=np.asarray(tracks.column("instance_token").to_pylist(), object),
                   boxes=arr, velocity0=vel, timestamp_us=ts,
                   num_points=(tracks.column("num_lidar_pts").to_numpy(zero_copy_only=False)
                               .astype(np.int64)
                               + tracks.column("num_radar_pts").to_numpy(zero_copy_only=False)
                               .astype(np.int64)),
                   ego_dist_m=_f64(tracks, "ego_dist_m"),
                   steps_available=tracks.column("steps_available").to_numpy().astype(np.int64),
                   annotations_after=tracks.column("annotations_after").to_numpy()
                   .astype(np.int64),
                   subclass_6=np.asarray(tracks.column("subclass").to_pylist(), dtype=object))

    @classmethod
    def from_workspace(cls, data: Path) -> GroundTruth:
        from pipeline.workspace import Workspace

        ws = Workspace(Path(data))
        for name in ("samples", "gt_tracks", "gt_boxes"):
            if not ws.table_path(name).exists():
                raise FdInputError(f"workspace {data} lacks table {name}; run `fd prepare` first")
        return cls.from_tables(*(read_parquet(ws.table_path(name), name)
                                 for name in ("samples", "gt_tracks", "gt_boxes")))

    def subclass(self, horizon: int) -> np.ndarray:
        """(N,) subclass of each trajectory at `horizon` steps (None where it ends earlier)."""
        out = np.full(self.cls.shape[0], None, dtype=object)
        if horizon == 0:
            return out
        have = self.steps_available > horizon
        if horizon == HORIZON_STEPS:
            pre = np.array([v is not None for v in self.subclass_6], bool)
            out[pre] = self.subclass_6[pre]
            have &= ~pre
        i = np.flatnonzero(have)
        if i.size:
            dt = (self.timestamp_us[i, horizon] - self.timestamp_us[i, 0]) * 1e-6
            out[i] = subclass_of(self.boxes[i, 0], self.boxes[i, horizon], self.velocity0[i], dt)
        return out


def _np(col: pa.ChunkedArray) -> np.ndarray:
    """A NULL-free numeric column as numpy (a zero-copy view when it is one chunk)."""
    return col.chunk(0).to_numpy() if col.num_chunks == 1 else col.to_numpy()


def _f64(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column as float64 with NULL → NaN (a read-only zero-copy view when it can)."""
    col = table.column(name)
    if col.null_count == 0 and col.type == pa.float64():
        arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
        return np.asarray(arr.to_numpy(zero_copy_only=False), np.float64)
    return np.asarray(col.cast(pa.float64()).fill_null(np.nan).to_numpy(), dtype=np.float64)


@dataclass(frozen=True)
class Hypotheses:
    """Predicted trajectories, grouped by detection.

    D detections, H hypotheses (sorted by detection, then rank). Box parameters are separate
    (H, horizon + 1) arrays: for input rows already in order they are views of the input
    columns, not copies (hundreds of MB for nuScenes val).
    """

    methods: tuple[str, ...]
    method: np.ndarray  # (D,) int index into methods
    sample_idx: np.ndarray  # (D,) int64 into Samples
    detection_id: np.ndarray  # (D,) int64
    cls: np.ndarray  # (D,) object
    score: np.ndarray  # (D,) detection score of the rank-0 hypothesis
    first: np.ndarray  # (D,) index of the detection's rank-0 hypothesis
    count: np.ndarray  # (D,) hypotheses of the detection
    hyp_id: np.ndarray  # (H,) int: the `hypothesis` column
    hyp_forecast_score: np.ndarray  # (H,)
    x: np.ndarray  # (H, horizon + 1) centre x per step, m
    y: np.ndarray  # (H, horizon + 1) centre y per step, m
    w: np.ndarray  # (H, horizon + 1) width, m
    l: np.ndarray  # (H, horizon + 1) length, m
    yaw: np.ndarray  # (H, horizon + 1) rad
    velocity0: np.ndarray  # (H, 2), NaN where NULL

    def box(self, step: int, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(n, 5) x, y, w, l, yaw boxes of hypotheses `idx` at `step`."""
        return np.stack([a[idx, step] for a in (self.x, self.y, self.w, self.l, self.yaw)], -1)

    def xy(self, step: int, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(n, 2) centres of hypotheses `idx` at `step`."""
        return np.stack([self.x[idx, step], self.y[idx, step]], -1)

    @property
    def boxes(self) -> np.ndarray:
        """(H, horizon + 1, 5) x, y, w, l, yaw (a copy)."""
        return np.stack([self.x, self.y, self.w, self.l, self.yaw], -1)


def _validation_error(msg: str) -> FdInputError:
    return FdInputError(f"predictions: {msg}")


def detections_to_predictions(table: pa.Table) -> pa.Table:
    """A `detections` table → a one-step `predictions` table (hypothesis 0, step 0)."""
    t = conform(table, DETECTIONS, "detections")
    n = t.num_rows
    cols = {f.name: t.column(f.name) for f in DETECTIONS if f.name != "score"}
    cols["hypothesis"] = pa.array(np.zeros(n, np.int16))
    cols["step"] = pa.array(np.zeros(n, np.int8))
    cols["detection_score"] = t.column("score")
    cols["forecast_score"] = t.column("score")
    return pa.Table.from_pydict({f.name: cols[f.name] for f in PREDICTIONS}, schema=PREDICTIONS)


_STRING_KEYS = ("method", "sample_token", "class")


def as_predictions(table: pa.Table) -> pa.Table:
    """Accept a `predictions` or a `detections` table; return a `predictions` table.

    Dictionary-encoded string key columns (as read with `read_predictions`) stay encoded.
    """
    kept = {}
    for name in _STRING_KEYS:
        if name in table.column_names and pa.types.is_dictionary(table.schema.field(name).type):
            if not pa.types.is_string(table.schema.field(name).type.value_type):
                raise FdInputError(f"predictions: column {name} must hold strings")
            kept[name] = table.column(name)
            table = table.set_column(table.schema.get_field_index(name), name,
                                     pa.nulls(table.num_rows, pa.string()))
    if "step" not in table.column_names and "score" in table.column_names:
        table = detections_to_predictions(table)
    else:
        table = conform(table, PREDICTIONS, "predictions")
    for name, col in kept.items():
        table = table.set_column(table.schema.get_field_index(name), name, col)
    return table


def _narrow_int(n: int) -> type:
    """The narrowest signed integer type that holds 0 … n."""
    return next(t for t in (np.int8, np.int16, np.int32, np.int64) if n <= np.iinfo(t).max)


def _encode(col: pa.ChunkedArray) -> tuple[np.ndarray, list]:
    """A string (or dictionary<string>) column → (int codes, list of the values used); codes
    of the narrowest integer type (millions of rows: int8 codes are a quarter of int32)."""
    if pa.types.is_dictionary(col.type):
        col = col.unify_dictionaries()
        if col.num_chunks == 0:
            return np.zeros(0, np.int64), []
        values = col.chunk(0).dictionary.to_pylist()
        itype = _narrow_int(len(values))
        codes = np.concatenate([c.indices.to_numpy(zero_copy_only=False).astype(itype)
                                for c in col.chunks])
    else:
        enc = pc.dictionary_encode(col.combine_chunks())
        codes, values = enc.indices.to_numpy(zero_copy_only=False), enc.dictionary.to_pylist()
    used = np.zeros(len(values), bool)
    used[codes] = True  # (np.bincount would first widen millions of codes to int64)
    if used.all():
        return codes, values
    remap = np.cumsum(used) - 1
    return remap[codes], [v for v, u in zip(values, used) if u]


def read_parquet(path: Path, name: str, read_dictionary: Sequence[str] = ()) -> pa.Table:
    """Read a Parquet file or a folder of them (skipping dot-files) as one single-chunk-per-file
    table; `read_dictionary` columns (where present) come back dictionary-encoded.

    Uses `pq.ParquetFile` rather than `pq.read_table`: the latter imports pyarrow.dataset
    (≈ 0.5 s) and splits columns into many chunks. Memory-mapped: compressed pages are read
    from the page cache instead of being copied into fresh buffers first (several times less
    system time on this project's VMs, where first-touch memory is slow).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise FdInputError(f"{name} not found: {path}")
    files = sorted(p for p in path.glob("*.parquet") if not p.name.startswith(".")) \
        if path.is_dir() else [path]
    if not files:
        raise FdInputError(f"{name} folder holds no .parquet files: {path}")
    try:
        parts = []
        for f in files:
            names = pq.read_schema(f).names
            parts.append(pq.ParquetFile(f, memory_map=True, read_dictionary=[
                n for n in read_dictionary if n in names]).read())
        return pa.concat_tables(parts, promote_options="default") if len(parts) > 1 \
            else parts[0]
    except (pa.ArrowInvalid, OSError) as exc:
        raise FdInputError(f"cannot read {name} {path}: {exc}") from exc


def read_predictions(path: Path) -> pa.Table:
    """Read a predictions/detections Parquet file or folder, string keys dictionary-encoded
    (skips hashing millions of sample tokens)."""
    return read_parquet(path, "predictions", _STRING_KEYS)


def load_hypotheses(table: pa.Table, samples: Samples, horizon: int,
                    classes: Sequence[str]) -> Hypotheses:
    """Validate a `predictions` table and group it by detection. Raises FdInputError.

    Steps beyond `horizon` are dropped; classes not in `classes` are dropped.
    """
    t = as_predictions(table)
    for c in ("method", "sample_token", "class", "detection_id", "hypothesis", "step"):
        if t.column(c).null_count:
            raise _validation_error(f"column {c} has NULL values")
    cols_f64 = {}
    for c in ("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad", "detection_score",
              "forecast_score", "vx_mps", "vy_mps"):
        col = t.column(c)
        if c not in ("vx_mps", "vy_mps") and col.null_count:
            raise _validation_error(f"column {c} has NULL values")
        vals = cols_f64[c] = _f64(t, c)
        finite = np.isfinite(vals)
        if finite.all():
            continue
        bad = ~finite
        if c in ("vx_mps", "vy_mps") and col.null_count:
            bad &= ~np.asarray(col.is_null().to_numpy(zero_copy_only=False), bool)
        if bad.any():
            raise _validation_error(f"column {c} has {int(bad.sum())} NaN/inf value(s)")
    known = {o.value for o in ObjectClass}
    cls_code, cls_values = _encode(t.column("class"))
    unknown = sorted(set(cls_values) - known)
    if unknown:
        raise _validation_error(f"unknown class(es) {', '.join(unknown)}; known: "
                                f"{', '.join(sorted(known))}")
    # sample tokens
    s_code, s_vals = _encode(t.column("sample_token"))
    pos = {tok: i for i, tok in enumerate(samples.tokens)}
    s_map = np.array([pos.get(v, -1) for v in s_vals], np.int32)
    if (s_map < 0).any():
        missing = [v for v, m in zip(s_vals, s_map) if m < 0]
        raise _validation_error(f"{len(missing)} unknown sample token(s), e.g. "
                                f"{', '.join(missing[:3])}")
    # per-row arrays are kept narrow (int32 / int16 / int8): each int64 array of this length
    # is ~30 MB of fresh memory for nuScenes val, slow to touch on shared VMs
    sample_idx = s_map[s_code]
    m_code, m_names = _encode(t.column("method"))
    m_order = np.argsort(np.array(m_names, dtype=object))
    m_rank = np.empty(len(m_order), _narrow_int(len(m_order)))
    m_rank[m_order] = np.arange(len(m_order))
    method = m_rank[m_code]
    methods = tuple(sorted(m_names))
    det = np.asarray(_np(t.column("detection_id")), np.int64)
    hyp = _np(t.column("hypothesis"))  # int16
    step = _np(t.column("step"))  # int8
    if step.size and step.min() < 0:
        raise _validation_error("negative step")
    if hyp.size and hyp.min() < 0:
        raise _validation_error("negative hypothesis")

    # one sort over (method, sample, detection, hypothesis, step)
    if det.size and det.min() >= 0 and det.max() < 2 ** 31:
        det_rank = det  # already small non-negative ids: no need to densify
    else:
        det_rank = np.unique(det, return_inverse=True)[1].reshape(-1).astype(np.int64)
    dims = [len(methods), len(samples.tokens), int(det_rank.max()) + 1 if det.size else 1,
            int(hyp.max()) + 1 if hyp.size else 1, int(step.max()) + 1 if step.size else 1]
    if math.prod(dims) < 2 ** 62:
        # one int64 key per row: (((method, sample), detection), hypothesis), then step;
        # built in place
        hkey = np.multiply(method, dims[1], dtype=np.int64)
        hkey += sample_idx
        hkey *= dims[2]
        hkey += det_rank
        hkey *= dims[3]
        hkey += hyp
    else:  # pragma: no cover - astronomically many ids: densify the row keys first
        hkey = np.unique(np.stack([method, sample_idx, det_rank, hyp], 1), axis=0,
                         return_inverse=True)[1].reshape(-1)
    # the usual case: rows already in (hkey, step) order without duplicates
    same_h = hkey[1:] == hkey[:-1]
    identity = bool(np.all((hkey[1:] > hkey[:-1]) | (same_h & (step[1:] > step[:-1]))))
    order = None
    if not identity:
        key = hkey * dims[4]
        key += step
        order = np.argsort(key, kind="stable")
        key, hkey = key[order], hkey[order]
        dup = key[1:] == key[:-1]
        if dup.any():
            i = order[int(np.flatnonzero(dup)[0])]
            raise _validation_error(
                f"{int(dup.sum())} duplicate (method, sample_token, detection_id, hypothesis, "
                f"step) row(s), e.g. ({m_names[m_code[i]]}, "
                f"{samples.tokens[sample_idx[i]]}, {det[i]}, {hyp[i]}, {step[i]})")
        del key
        same_h = hkey[1:] == hkey[:-1]

    def row(pos):
        """Position(s) in key order → input row(s)."""
        return pos if order is None else order[pos]

    # hypothesis boundaries (rows of one hypothesis are consecutive, steps ascending)
    new_h = np.ones(hkey.size, bool)
    new_h[1:] = ~same_h
    h_start = np.flatnonzero(new_h)
    h_len = np.diff(np.r_[h_start, hkey.size])
    n_steps_needed = horizon + 1
    o_st = step if identity else step[order]
    # steps 0..horizon must all be there: the first n rows of a hypothesis are 0, 1, …, n−1
    steps_ok = h_len >= n_steps_needed
    if steps_ok.all():
        steps_ok = o_st[h_start + n_steps_needed - 1] == horizon
    if not np.all(steps_ok):
        b = int(np.flatnonzero(~steps_ok)[0])
        i = row(h_start[b])
        raise _validation_error(
            f"{int((~steps_ok).sum())} hypothesis(es) without all steps 0..{horizon}, e.g. "
            f"sample {samples.tokens[sample_idx[i]]}, detection_id {det[i]}, hypothesis "
            f"{hyp[i]} (use --horizon-steps to evaluate shorter forecasts)")
    r0 = row(h_start)  # (H,) input row of each hypothesis' step 0
    fscore = cols_f64["forecast_score"][r0]
    # detection boundaries, then ranks by forecast score within a detection
    dkey = hkey[h_start] // dims[3] if math.prod(dims) < 2 ** 62 else \
        (method[r0].astype(np.int64) * dims[1] + sample_idx[r0]) * dims[2] + det_rank[r0]
    del hkey
    new_d = np.ones(h_start.size, bool)
    new_d[1:] = dkey[1:] != dkey[:-1]
    d_of_h = np.cumsum(new_d) - 1
    hyp_ids = hyp[r0].astype(np.int64)
    ranked = bool(np.all(new_d[1:] | (fscore[1:] <= fscore[:-1])))  # already ranked
    pos = h_start
    if not ranked:
        rank_order = np.lexsort((hyp_ids, -fscore, d_of_h))
        pos, r0, fscore, hyp_ids = pos[rank_order], r0[rank_order], fscore[rank_order], \
            hyp_ids[rank_order]
    # (H, horizon+1) box parameters; the usual input (in order, exactly the steps needed)
    # is a reshape of the columns
    contiguous = order is None and ranked and bool(np.all(h_len == n_steps_needed))
    src = None if contiguous else row(pos[:, None] + np.arange(n_steps_needed)[None, :])
    box = {c: cols_f64[c].reshape(-1, n_steps_needed) if contiguous else cols_f64[c][src]
           for c in ("x_m", "y_m", "w_m", "l_m", "yaw_rad")}
    vel0 = np.stack([cols_f64["vx_mps"][r0], cols_f64["vy_mps"][r0]], -1)
    d_start = np.flatnonzero(new_d)
    d_count = np.diff(np.r_[d_start, h_start.size])
    cls_names = np.asarray(cls_values, dtype=object)
    h_cls_code = cls_code[r0]
    first = d_start
    if np.any(np.repeat(h_cls_code[first], d_count) != h_cls_code):
        raise _validation_error("a detection's hypotheses have different classes")
    d_cls = cls_names[h_cls_code[first]]
    keep_cls = np.isin(d_cls, np.array(list(classes), dtype=object))
    dscore = cols_f64["detection_score"][r0]
    hm, hs = method[r0], sample_idx[r0]
    hyps = Hypotheses(methods=methods, method=hm[d_start].astype(np.int64),
                      sample_idx=hs[d_start].astype(np.int64),
                      detection_id=det[r0[first]], cls=d_cls, score=dscore[first], first=first,
                      count=d_count, hyp_id=hyp_ids, hyp_forecast_score=fscore,
                      x=box["x_m"], y=box["y_m"], w=box["w_m"], l=box["l_m"],
                      yaw=box["yaw_rad"], velocity0=vel0)
    return _select_detections(hyps, keep_cls)


def _select_detections(h: Hypotheses, keep: np.ndarray) -> Hypotheses:
    """Keep detections where `keep` (D,) is true, with their hypotheses."""
    if keep.all():
        return h
    d = np.flatnonzero(keep)
    counts = h.count[d]
    hyp_idx = np.repeat(h.first[d], counts) + _ranks(counts)
    first = np.r_[0, np.cumsum(counts)[:-1]].astype(np.int64) if d.size else d
    return Hypotheses(methods=h.methods, method=h.method[d], sample_idx=h.sample_idx[d],
                      detection_id=h.detection_id[d], cls=h.cls[d], score=h.score[d],
                      first=first, count=counts, hyp_id=h.hyp_id[hyp_idx],
                      hyp_forecast_score=h.hyp_forecast_score[hyp_idx],
                      x=h.x[hyp_idx], y=h.y[hyp_idx], w=h.w[hyp_idx], l=h.l[hyp_idx],
                      yaw=h.yaw[hyp_idx], velocity0=h.velocity0[hyp_idx])


def _ranks(counts: np.ndarray) -> np.ndarray:
    """[2, 3] → [0, 1, 0, 1, 2]."""
    if counts.size == 0:
        return np.zeros(0, np.int64)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    return np.arange(int(counts.sum())) - np.repeat(starts, counts)


# ----------------------------------------------------------------------------- matching


def _padded(group: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Items with group ids → (n_groups, max) index matrix (−1 padded) and per-item slot."""
    order = np.argsort(group, kind="stable")
    counts = np.bincount(group, minlength=n_groups)
    width = int(counts.max()) if counts.size and counts.max() > 0 else 1
    slot = np.empty(group.size, np.int64)
    slot[order] = _ranks(counts)
    pad = np.full((n_groups, width), -1, np.int64)
    pad[group, slot] = np.arange(group.size)
    return pad, slot


def greedy_match(det_group: np.ndarray, det_rank: np.ndarray, det_xy: np.ndarray,
                 gt_pad: np.ndarray, gt_xy: np.ndarray, thresholds: Sequence[float],
                 gate: np.ndarray | None = None) -> np.ndarray:
    """Greedy nearest-centre matching, all groups at once, one round per score rank.

    det_group (D,): row of `gt_pad` holding the candidate GTs of each detection's
    (method, sample, class); det_rank (D,): 0-based rank of the detection in its group by
    matching order; det_xy (D, 2); gt_pad (R, W) GT indices (−1 padded); gt_xy (G, 2).
    Each detection takes the nearest GT not taken by an earlier detection of its group if the
    distance is < threshold (and `gate(d, g)` where given, a (D, W) bool mask).
    Returns (T, D) matched GT index, −1 when unmatched.
    """
    thr = np.asarray(thresholds, np.float64)
    n_t, n_d = thr.size, det_group.size
    out = np.full((n_t, n_d), -1, np.int64)
    if n_d == 0 or gt_xy.shape[0] == 0:
        return out
    pad_valid = gt_pad >= 0
    gxy = gt_xy[np.maximum(gt_pad, 0)]  # (R, W, 2)

    def dists(idx):  # (m, W) distance of detections idx to their group's GTs, inf if none
        rows = det_group[idx]
        diff = gxy[rows] - det_xy[idx, None, :]
        dist = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        dist[~pad_valid[rows]] = np.inf
        if gate is not None:
            dist[~gate[idx]] = np.inf
        return dist

    # A detection with no GT closer than the largest threshold takes nothing and changes
    # nothing for the others: leave it out of the rounds (most false positives). Squared
    # distances with a margin: this may keep a few too many, never too few.
    gx, gy = gxy[..., 0].copy(), gxy[..., 1].copy()
    gx[~pad_valid] = np.inf
    reach2 = (thr.max() * (1 + 1e-6)) ** 2
    chunk = max(1, 2 ** 20 // gt_pad.shape[1])
    near = np.zeros(n_d, bool)
    for lo in range(0, n_d, chunk):
        sl = slice(lo, lo + chunk)
        rows = det_group[sl]
        d2 = (gx[rows] - det_xy[sl, 0, None]) ** 2 + (gy[rows] - det_xy[sl, 1, None]) ** 2
        if gate is not None:
            d2[~gate[sl]] = np.inf
        near[sl] = (d2 < reach2).any(axis=1)
    cand = np.flatnonzero(near)
    if cand.size == 0:
        return out
    # rounds: the r-th remaining detection of every group, in matching order
    cand = cand[np.lexsort((det_rank[cand], det_group[cand]))]
    grp = det_group[cand]
    round_of = _ranks(np.diff(np.flatnonzero(np.r_[True, grp[1:] != grp[:-1], True])))
    by_round = np.argsort(round_of, kind="stable")
    bounds = np.searchsorted(round_of[by_round], np.arange(int(round_of.max()) + 2))
    taken = np.zeros((gt_pad.shape[0], n_t, gt_pad.shape[1]), bool)  # (R, T, W)
    for r in range(int(round_of.max()) + 1):
        idx = cand[by_round[bounds[r]:bounds[r + 1]]]
        rows = det_group[idx]
        dist = dists(idx)  # (m, W)
        # all thresholds at once; a group has one detection per rank, so rows are distinct
        dt = np.where(taken[rows], np.inf, dist[:, None, :])  # (m, T, W)
        j = np.argmin(dt, axis=2)  # (m, T)
        ok = np.take_along_axis(dt, j[..., None], axis=2)[..., 0] < thr
        i_ok, t_ok = np.nonzero(ok)
        j_ok = j[i_ok, t_ok]
        out[t_ok, idx[i_ok]] = gt_pad[rows[i_ok], j_ok]
        taken[rows[i_ok], t_ok, j_ok] = True
    return out


# ----------------------------------------------------------------------------- AP


def average_precision(tp: np.ndarray, score: np.ndarray, npos: int, min_recall: float = 0.1,
                      min_precision: float = 0.1, n_points: int = 101) -> float:
    """nuScenes AP of predictions sorted by descending score (tp (n,) bool, score (n,))."""
    if npos == 0 or tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp, dtype=np.float64)
    if ctp[-1] == 0:
        return 0.0
    cfp = np.arange(1, tp.size + 1, dtype=np.float64) - ctp
    last = np.r_[score[1:] != score[:-1], True]  # end of each group of equal scores
    prec = ctp[last] / (cfp[last] + ctp[last])
    rec = ctp[last] / float(npos)
    p = np.interp(np.linspace(0, 1, n_points), rec, prec, right=0)
    p = p[round((n_points - 1) * min_recall) + 1:] - min_precision
    p[p < 0] = 0
    return float(np.mean(p)) / (1.0 - min_precision)


def displacement_at_recall(err: np.ndarray, npos: int, recall: float) -> float:
    """Mean of `err` (errors of the TPs in score order) over the shortest prefix reaching
    `recall` of `npos` positives; NaN when the recall is not reached."""
    m = math.ceil(recall * npos - 1e-9)
    if npos == 0 or m > err.size or m <= 0:
        return math.nan
    return float(np.mean(err[:m]))


def displacement_avg_recall(err: np.ndarray, npos: int, min_recall: float = 0.1,
                            n_points: int = 101) -> float:
    """Mean over recall points r > min_recall (of n_points in [0, 1]) that are reached of the
    mean error of the TPs up to recall r (SPF2-style average over recall)."""
    if npos == 0 or err.size == 0:
        return math.nan
    r = np.linspace(0, 1, n_points)[round((n_points - 1) * min_recall) + 1:]
    m = np.ceil(r * npos - 1e-9).astype(np.int64)
    m = m[(m >= 1) & (m <= err.size)]
    if m.size == 0:
        return math.nan
    cm = np.cumsum(err) / np.arange(1, err.size + 1)
    return float(np.mean(cm[m - 1]))


# ----------------------------------------------------------------------------- evaluation


@dataclass
class EvalResult:
    """metrics (schemas.METRICS), matches (schemas.MATCHES), the config and an input summary.

    The matches rows (millions for nuScenes val) are built only when asked for, or streamed
    part by part to a file by `write_matches`.
    """

    metrics: pa.Table
    config: EvalConfig
    summary: dict = field(default_factory=dict)
    match_parts: MatchParts | None = field(default=None, repr=False)
    _encoded: pa.Table | None = field(default=None, repr=False)
    _matches: pa.Table | None = field(default=None, repr=False)

    @property
    def matches_encoded(self) -> pa.Table:
        """MATCHES with dictionary-encoded string columns (cheaper to build and filter)."""
        if self._encoded is None:
            self._encoded = _MATCHES_ENCODED.empty_table() if self.match_parts is None \
                else self.match_parts.table()
        return self._encoded

    @property
    def matches(self) -> pa.Table:
        """The per-match table with exactly the schemas.MATCHES types."""
        if self._matches is None:
            self._matches = self.matches_encoded.cast(MATCHES)
        return self._matches

    @property
    def num_matches(self) -> int:
        """Rows of the matches table (without building it)."""
        return 0 if self.match_parts is None else self.match_parts.num_rows

    def write_matches(self, path: Path) -> Path:
        """Write the matches table to `path` atomically, one row group per part."""
        if self._encoded is not None or self.match_parts is None:
            return write_matches([self.matches_encoded], path)
        return write_matches(self.match_parts.tables(), path)

    def value(self, metric: str, *, method: str | None = None, cls: str = "car",
              subclass: str = ALL, k: int = 1, threshold_m: float | None = None) -> float:
        """One metric value (None threshold: the average over thresholds)."""
        m = self.metrics
        mask = (pc.equal(m["metric"], metric).to_numpy(zero_copy_only=False)
                & pc.equal(m["class"], cls).to_numpy(zero_copy_only=False)
                & pc.equal(m["subclass"], subclass).to_numpy(zero_copy_only=False)
                & (m["k"].to_numpy() == k))
        if method is not None:
            mask &= pc.equal(m["method"], method).to_numpy(zero_copy_only=False)
        th = m["threshold_m"].to_numpy(zero_copy_only=False)
        mask &= np.isnan(th) if threshold_m is None else np.isclose(th, threshold_m)
        vals = m["value"].to_numpy(zero_copy_only=False)[mask]
        if vals.size != 1:
            raise KeyError(f"{vals.size} rows for {metric} {method} {cls} {subclass} k={k} "
                           f"threshold={threshold_m}")
        return float(vals[0])


def _gt_status(gt: GroundTruth, config: EvalConfig, in_eval: np.ndarray, cls_name: str,
               range_m: float) -> np.ndarray:
    """(N,) int8: 0 = not used, 1 = counts (positive), 2 = ignored (matchable, not counted)."""
    h = config.horizon_steps
    base = in_eval[gt.sample_idx] & (gt.cls == cls_name) & (gt.num_points >= config.min_points) \
        & (gt.ego_dist_m < range_m)
    status = np.zeros(gt.cls.shape[0], np.int8)
    if h == 0:
        status[base] = 1
        return status
    complete = gt.steps_available > h
    if config.min_annotations_after:
        complete &= gt.annotations_after >= config.min_annotations_after
    status[base & complete] = 1
    if config.incomplete_future is IncompleteFuture.IGNORE:
        status[base & ~complete] = 2
    return status


def evaluate(gt: GroundTruth, predictions: pa.Table | Hypotheses, config: EvalConfig, *,
             split: str | None = None, allow_subset: bool = False,
             sample_tokens: Sequence[str] | None = None) -> EvalResult:
    """Evaluate every method of `predictions` against `gt`.

    The evaluated samples are `sample_tokens` if given, else the samples of `split` (every
    sample if None). The table (all methods together) must cover all of them unless
    `allow_subset`, in which case the ground truth is restricted to the covered samples.
    """
    s = gt.samples
    h = config.horizon_steps
    cls_names = [c.name.value for c in config.classes]
    timings = Timings(load=0.0, match=0.0, metrics=0.0)
    with timings("load"):
        hyps = predictions if isinstance(predictions, Hypotheses) else \
            load_hypotheses(predictions, s, h, cls_names)
    # --- the evaluated sample set
    if sample_tokens is not None:
        pos = {t: i for i, t in enumerate(s.tokens)}
        bad = [t for t in sample_tokens if t not in pos]
        if bad:
            raise FdInputError(f"{len(bad)} unknown sample token(s), e.g. {', '.join(bad[:3])}")
        in_eval = np.zeros(s.tokens.size, bool)
        in_eval[[pos[t] for t in sample_tokens]] = True
        scope = f"{int(in_eval.sum())} given sample tokens"
    elif split is not None:
        in_eval = s.split == split
        if not in_eval.any():
            known = ", ".join(sorted(set(s.split.tolist())))
            raise FdInputError(f"no sample of split {split!r} in the workspace; splits: {known}")
        scope = f"split {split}"
    else:
        in_eval = np.ones(s.tokens.size, bool)
        scope = "all samples"
    n_eval = int(in_eval.sum())
    summary: dict = {"scope": scope, "samples_in_scope": n_eval, "methods": {}}
    outside = ~in_eval[hyps.sample_idx]
    if outside.any():
        toks = sorted(set(s.tokens[hyps.sample_idx[outside]].tolist()))
        raise FdInputError(f"predictions hold {len(toks)} sample(s) outside {scope}, e.g. "
                           f"{', '.join(toks[:3])}")
    if not hyps.methods:
        raise FdInputError("predictions table is empty")
    # Coverage is a property of the table: a sample that some method predicts on is covered,
    # and a method with no row there predicted nothing (cp-static skips moving-only samples).
    covered = np.zeros(s.tokens.size, bool)
    covered[hyps.sample_idx] = True
    for mi, name in enumerate(hyps.methods):
        summary["methods"][name] = {
            "samples_with_predictions": int(np.unique(hyps.sample_idx[hyps.method == mi]).size),
            "detections": int((hyps.method == mi).sum())}
    n_cov = int((covered & in_eval).sum())
    if n_cov < n_eval and not allow_subset:
        raise FdInputError(f"predictions cover {n_cov} of the {n_eval} samples of {scope}; "
                           "pass --allow-subset to evaluate on the covered samples only")
    if allow_subset:
        in_eval = in_eval & covered
        summary["subset"] = (f"ground truth restricted to the {int(in_eval.sum())} covered "
                             f"samples of the {n_eval} in {scope}")
    summary["samples_evaluated"] = int(in_eval.sum())

    metric_rows: list[dict] = []
    match_parts: list[dict] = []
    summary["ground_truth"] = {}
    with timings("match"):  # less the metrics time spent inside, subtracted below
        hyp_sub = _hypothesis_subclass(hyps, s, h)
        for cc in config.classes:
            _evaluate_class(gt, hyps, hyp_sub, config, cc, in_eval, metric_rows, match_parts,
                            summary, timings)
    timings["match"] -= timings.get("metrics", 0.0)
    with timings("metrics"):
        metrics = pa.Table.from_pylist(metric_rows, schema=METRICS)
    summary["timings_s"] = timings
    return EvalResult(metrics=metrics, config=config, summary=summary,
                      match_parts=MatchParts(match_parts, hyps, s, gt, tuple(cls_names)))


class Timings(dict):
    """Wall seconds per stage (`load`, `match`, `metrics`, `write`), summed over uses of
    `with timings(stage): …`."""

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[stage] = self.get(stage, 0.0) + time.perf_counter() - t0


def _evaluate_class(gt: GroundTruth, hyps: Hypotheses, hyp_sub: np.ndarray, config: EvalConfig,
                    cc: ClassConfig,
                    in_eval: np.ndarray, metric_rows: list, match_parts: list,
                    summary: dict, timings: Timings) -> None:
    s = gt.samples
    h = config.horizon_steps
    name = cc.name.value
    status = _gt_status(gt, config, in_eval, name, cc.range_m)
    g_idx = np.flatnonzero(status > 0)
    g_status = status[g_idx]
    g_sub = to_codes(gt.subclass(h)[g_idx])  # int8, −1 = none
    g_xy = gt.boxes[g_idx][:, :, :2]  # (G, 7, 2)
    pos_mask = g_status == 1
    npos = {ALL: int(pos_mask.sum())}
    for i, sc in enumerate(SUBCLASSES):
        npos[sc] = int((pos_mask & (g_sub == i)).sum())
    summary["ground_truth"][name] = {"positives": npos, "ignored": int((g_status == 2).sum())}
    if g_idx.size == 0:  # lookups below index GT 0 for unmatched detections: keep one dummy
        g_status_l, g_sub_l = np.zeros(1, np.int8), np.full(1, -1, np.int8)
        g_idx_l, g_xy_l = np.full(1, -1), np.full((1,) + g_xy.shape[1:], np.nan)
    else:
        g_status_l, g_sub_l, g_idx_l, g_xy_l = g_status, g_sub, g_idx, g_xy

    # detections of this class, in range, ≤ max_boxes_per_sample per (method, sample)
    d_all = np.flatnonzero(hyps.cls == name)
    xy0 = hyps.xy(0, hyps.first[d_all])
    ego = s.ego_xy[hyps.sample_idx[d_all]]
    in_range = np.hypot(xy0[:, 0] - ego[:, 0], xy0[:, 1] - ego[:, 1]) < cc.range_m
    d_idx = d_all[in_range]
    n_methods = len(hyps.methods)
    S = s.tokens.size
    grp = hyps.method[d_idx] * S + hyps.sample_idx[d_idx]
    # matching order within a group: score desc, detection_id asc
    order = np.lexsort((hyps.detection_id[d_idx], -hyps.score[d_idx], grp))
    d_idx, grp = d_idx[order], grp[order]
    g_start = np.r_[True, grp[1:] != grp[:-1]] if grp.size else np.zeros(0, bool)
    starts = np.flatnonzero(g_start)
    rank = np.arange(grp.size) - np.repeat(starts, np.diff(np.r_[starts, grp.size]))
    capped = rank < config.max_boxes_per_sample
    n_capped = int((~capped).sum())
    d_idx, grp, rank = d_idx[capped], grp[capped], rank[capped]
    summary.setdefault("predictions", {})[name] = {
        "detections": int(d_all.size), "out_of_range": int((~in_range).sum()),
        "over_max_boxes_per_sample": n_capped, "evaluated": int(d_idx.size)}

    # GT candidates per (method, sample) group: the same GT rows for every method
    gt_row_of_sample, _ = _padded(gt.sample_idx[g_idx], S)  # (S, W) local GT indices
    gt_pad = np.tile(gt_row_of_sample, (n_methods, 1))  # row = method * S + sample
    cur_thr = cc.current_thresholds_m
    fin_thr = cc.final_thresholds_m
    n_d = d_idx.size
    first = hyps.first[d_idx]
    d_score = hyps.score[d_idx]
    d_method = hyps.method[d_idx]
    by_score = np.argsort(-d_score, kind="stable")
    cls_code = [c.name.value for c in config.classes].index(name)
    rank0_matched = None  # matching of the rank-0 step-0 boxes: the same for every K
    for k in config.ks:
        kk = np.minimum(hyps.count[d_idx], k)  # (n,) candidates per detection
        cand = first[:, None] + np.arange(k)[None, :]  # (n, k) hypothesis indices
        cand_ok = np.arange(k)[None, :] < kk[:, None]
        cand = np.where(cand_ok, cand, first[:, None])
        if config.topk_rule is TopKRule.REFERENCE_GATED and k > 1 and h > 0:
            chosen = _reference_topk(hyps, cand, cand_ok, grp, rank, gt_pad, g_xy, h, cc)
            cand = chosen[:, None]
            cand_ok = np.ones((n_d, 1), bool)
            matched = greedy_match(grp, rank, hyps.xy(0, chosen), gt_pad,
                                   g_xy[:, 0, :], cur_thr)  # (T, n)
        else:
            if rank0_matched is None:
                rank0_matched = greedy_match(grp, rank, hyps.xy(0, first), gt_pad,
                                             g_xy[:, 0, :], cur_thr)
            matched = rank0_matched
        # by score for AP: all methods together here, separated below
        for t, (dthr, fthr) in enumerate(zip(cur_thr, fin_thr)):
            m = matched[t]
            has = m >= 0
            mg = np.maximum(m, 0)
            ignored = has & (g_status_l[mg] == 2)
            tp_det = has & ~ignored
            ev = cand[:, 0].copy()
            ade = np.full(n_d, np.nan)
            fde = np.full(n_d, np.nan)
            if h > 0:
                # errors of the top-K candidates vs the matched GT; keep the min-FDE one
                i = np.flatnonzero(tp_det)
                gxy = g_xy_l[m[i]][:, None, : h + 1, :]
                err = np.hypot(hyps.x[cand[i]] - gxy[..., 0],
                               hyps.y[cand[i]] - gxy[..., 1])  # (m, k, h+1)
                best = np.argmin(np.where(cand_ok[i], err[:, :, h], np.inf), axis=1)
                ev[i] = cand[i, best]
                e_best = err[np.arange(i.size), best]
                ade[i] = e_best.mean(axis=1)
                fde[i] = e_best[:, h]
                tp_f = tp_det & (np.nan_to_num(fde, nan=np.inf) < fthr)
            else:
                tp_f = tp_det
            p_sub = hyp_sub[ev]
            gsub = np.where(has, g_sub_l[mg], -1).astype(np.int8)
            label = np.where(tp_det, gsub, p_sub)
            match_parts.append({
                "det": d_idx, "k": k, "threshold_m": dthr, "final_threshold_m": fthr if h > 0 else np.nan,
                "hyp": ev, "gt": np.where(has, g_idx_l[mg], -1), "tp_det": tp_det, "tp_f": tp_f,
                "ignored": ignored, "ade": ade, "fde": fde, "pred_subclass": p_sub, "gt_subclass": gsub,
                "cls": cls_code})
            # one global score order for AP; ignored predictions leave the sequence
            o = by_score[~ignored[by_score]]
            for mi, method in enumerate(hyps.methods):
                sel = o[d_method[o] == mi] if n_methods > 1 else o
                with timings("metrics"):
                    _accumulate(metric_rows, method, name, k, dthr, fthr, config, npos,
                                d_score[sel], tp_det[sel], tp_f[sel], label[sel], ade[sel],
                                fde[sel])
    with timings("metrics"):
        _averages(metric_rows, name, config)


def _hypothesis_subclass(hyps: Hypotheses, s: Samples, h: int) -> np.ndarray:
    """(H,) int8 motion subclass code of every predicted trajectory at horizon h (−1 if h = 0)."""
    n = hyps.hyp_id.size
    if h == 0 or n == 0:
        return np.full(n, -1, np.int8)
    det_of_hyp = np.repeat(np.arange(hyps.count.size), hyps.count)
    dt = s.horizon_dt_s(hyps.sample_idx[det_of_hyp], h)
    return subclass_codes(hyps.box(0), hyps.box(h), hyps.velocity0, dt)


def _reference_topk(hyps: Hypotheses, cand: np.ndarray, cand_ok: np.ndarray, grp: np.ndarray,
                    rank: np.ndarray, gt_pad: np.ndarray, g_xy: np.ndarray, h: int,
                    cc: ClassConfig) -> np.ndarray:
    """The reference code's K > 1 choice (BRIEF §4): in score order, each detection's rank-0
    step-0 box finds the nearest GT not yet claimed in its (method, sample); among its top-K
    hypotheses within the gates (current < gate_current, final < gate_final of that GT) the
    one with the smallest final distance is chosen and the GT is claimed; otherwise rank 0.
    Returns (n,) chosen hypothesis index."""
    n = cand.shape[0]
    chosen = cand[:, 0].copy()
    if n == 0 or g_xy.shape[0] == 0:
        return chosen
    taken = np.zeros(gt_pad.shape, bool)
    valid = gt_pad >= 0
    gxy0 = g_xy[np.maximum(gt_pad, 0), 0]  # (R, W, 2)
    by_rank = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[by_rank], np.arange(int(rank.max()) + 2))
    for r in range(int(rank.max()) + 1):
        idx = by_rank[bounds[r]:bounds[r + 1]]
        rows = grp[idx]
        p0 = hyps.xy(0, cand[idx, 0])
        d = np.hypot(gxy0[rows][..., 0] - p0[:, None, 0], gxy0[rows][..., 1] - p0[:, None, 1])
        d[~valid[rows] | taken[rows]] = np.inf
        j = np.argmin(d, axis=1)
        dmin = d[np.arange(idx.size), j]
        has = np.isfinite(dmin)
        g = gt_pad[rows, j]
        gmin = np.maximum(g, 0)
        px, py = hyps.x[cand[idx]], hyps.y[cand[idx]]  # (m, k, h+1)
        cur = np.hypot(px[:, :, 0] - g_xy[gmin, None, 0, 0], py[:, :, 0] - g_xy[gmin, None, 0, 1])
        fin = np.hypot(px[:, :, h] - g_xy[gmin, None, h, 0], py[:, :, h] - g_xy[gmin, None, h, 1])
        fin = np.where(np.isnan(fin), np.inf, fin)
        gate = cand_ok[idx] & (cur < cc.topk_gate_current_m) & (fin < cc.topk_gate_final_m) \
            & has[:, None]
        fin_g = np.where(gate, fin, np.inf)
        b = np.argmin(fin_g, axis=1)
        ok = gate.any(axis=1)
        chosen[idx[ok]] = cand[idx[ok], b[ok]]
        taken[rows[ok], j[ok]] = True
    return chosen


def _accumulate(rows: list, method: str, cls: str, k: int, dthr: float, fthr: float,
                config: EvalConfig, npos: dict, score: np.ndarray, tp_det: np.ndarray,
                tp_f: np.ndarray, label: np.ndarray, ade: np.ndarray, fde: np.ndarray) -> None:
    """Metric rows of one (method, class, K, threshold pair) for `all` and each subclass.

    Inputs are sorted by descending score; label: (n,) int8 subclass code of each prediction.
    """
    h = config.horizon_steps
    subs = (ALL,) + (SUBCLASSES if h > 0 else ())
    for sc in subs:
        sel = slice(None) if sc == ALL else (label == SUBCLASSES.index(sc))
        sc_score, sc_tp, sc_tpf = score[sel], tp_det[sel], tp_f[sel]
        n = npos[sc]
        base = dict(method=method, **{"class": cls}, subclass=sc, k=k)
        ap = average_precision(sc_tp, sc_score, n, config.min_recall, config.min_precision,
                               config.recall_points)
        rows.append(dict(base, metric="AP_det", threshold_m=dthr, final_threshold_m=None,
                         value=ap))
        if h == 0:
            continue
        apf = average_precision(sc_tpf, sc_score, n, config.min_recall, config.min_precision,
                                config.recall_points)
        rows.append(dict(base, metric="AP_f", threshold_m=dthr, final_threshold_m=fthr,
                         value=apf))
        a, f = ade[sel][sc_tp], fde[sel][sc_tp]
        vals = {
            "ADE": displacement_avg_recall(a, n, config.min_recall, config.recall_points),
            "FDE": displacement_avg_recall(f, n, config.min_recall, config.recall_points),
            "MR": float(np.mean(f > config.miss_threshold_m)) if f.size else math.nan,
        }
        for r in config.displacement_recalls:
            pct = round(r * 100)
            vals[f"ADE@{pct}"] = displacement_at_recall(a, n, r)
            vals[f"FDE@{pct}"] = displacement_at_recall(f, n, r)
        for metric, v in vals.items():
            rows.append(dict(base, metric=metric, threshold_m=dthr, final_threshold_m=None,
                             value=None if math.isnan(v) else v))


def _averages(rows: list, cls: str, config: EvalConfig) -> None:
    """Append threshold-averaged rows and the `mean` subclass for class `cls` (in place)."""
    mine = [r for r in rows if r["class"] == cls and r["threshold_m"] is not None]
    groups: dict[tuple, list] = {}
    for r in mine:
        groups.setdefault((r["method"], r["subclass"], r["metric"], r["k"]), []).append(
            r["value"])
    avg = []
    for (method, sc, metric, k), vals in groups.items():
        v = None if any(x is None for x in vals) else float(np.mean(vals))
        avg.append(dict(method=method, **{"class": cls}, subclass=sc, metric=metric, k=k,
                        threshold_m=None, final_threshold_m=None, value=v))
    rows.extend(avg)
    if config.horizon_steps == 0:
        return
    mine = [r for r in rows if r["class"] == cls and r["subclass"] in SUBCLASSES]
    groups = {}
    for r in mine:
        groups.setdefault((r["method"], r["metric"], r["k"], r["threshold_m"],
                           r["final_threshold_m"]), []).append(r["value"])
    for (method, metric, k, th, fth), vals in groups.items():
        v = None if len(vals) != 3 or any(x is None for x in vals) else float(np.mean(vals))
        rows.append(dict(method=method, **{"class": cls}, subclass=MEAN, metric=metric, k=k,
                         threshold_m=th, final_threshold_m=fth, value=v))


def _dict_strings(codes: np.ndarray, names: Sequence[str]) -> pa.Array:
    """int codes (−1 = NULL) → string array, through a dictionary (fast for many rows) with
    the narrowest index type that holds len(names)."""
    codes = np.asarray(codes)
    null = codes < 0
    idx = pa.array(codes.astype(_narrow_int(len(names)), copy=False),
                   mask=null if null.any() else None)
    return pa.DictionaryArray.from_arrays(idx, pa.array(list(names), pa.string()))


def _masked(values: np.ndarray) -> pa.Array:
    """float array with NaN → NULL."""
    nan = np.isnan(values)
    return pa.array(values, mask=nan if nan.any() else None)


_MATCHES_ENCODED = pa.schema([
    pa.field(f.name, pa.dictionary(pa.int32(), pa.string())) if pa.types.is_string(f.type)
    else f for f in MATCHES])


@dataclass(frozen=True, eq=False)
class MatchParts:
    """The per-match arrays of each evaluated (class, K, threshold), and what turns them into
    MATCHES rows."""

    parts: list[dict]
    hyps: Hypotheses
    samples: Samples
    gt: GroundTruth
    classes: tuple[str, ...]

    @property
    def num_rows(self) -> int:
        return sum(p["det"].size for p in self.parts)

    def table(self) -> pa.Table:
        """All rows, string columns dictionary-encoded."""
        return _matches_table(self.parts, self.hyps, self.samples, self.gt, self.classes)

    def tables(self) -> Iterator[pa.Table]:
        """The rows part by part (one full-size table never exists at once)."""
        for p in self.parts:
            yield _matches_table([p], self.hyps, self.samples, self.gt, self.classes)


def _matches_table(parts: list[dict], hyps: Hypotheses, s: Samples, gt: GroundTruth,
                   classes: Sequence[str]) -> pa.Table:
    """The MATCHES rows of every (class, K, threshold) part, string columns dictionary-encoded.

    Columns are gathered straight into their final dtype (≈ 3.5 M rows for nuScenes val):
    each full-length temporary costs tens of MB of fresh memory."""
    if not parts:
        return _MATCHES_ENCODED.empty_table()
    sizes = [p["det"].size for p in parts]

    def cat(key, dtype):
        return np.concatenate([np.asarray(p[key], dtype) for p in parts])

    def gather(values, key):  # values[p[key]] of every part, concatenated
        return np.concatenate([values[p[key]] for p in parts])

    def rep(key, dtype):
        return np.repeat(np.array([p[key] for p in parts], dtype), sizes)

    hyp_id = hyps.hyp_id.astype(np.int16)
    cols = {
        "method": _dict_strings(gather(hyps.method, "det"), hyps.methods),
        "sample_token": _dict_strings(gather(hyps.sample_idx, "det"), s.tokens.tolist()),
        "detection_id": pa.array(gather(hyps.detection_id, "det")),
        "class": _dict_strings(rep("cls", np.int8), classes),
        "k": pa.array(rep("k", np.int16)),
        "threshold_m": pa.array(rep("threshold_m", np.float64)),
        "final_threshold_m": _masked(rep("final_threshold_m", np.float64)),
        "hypothesis": pa.array(gather(hyp_id, "hyp")),
        "detection_score": pa.array(gather(hyps.score, "det")),
        "forecast_score": pa.array(gather(hyps.hyp_forecast_score, "hyp")),
        "instance_token": _dict_strings(cat("gt", np.int32), gt.instance_token.tolist()),
        "tp_det": pa.array(cat("tp_det", bool)),
        "tp_f": pa.array(cat("tp_f", bool)),
        "ignored": pa.array(cat("ignored", bool)),
        "ade_m": _masked(cat("ade", np.float64)),
        "fde_m": _masked(cat("fde", np.float64)),
        "pred_subclass": _dict_strings(cat("pred_subclass", np.int8), SUBCLASSES),
        "gt_subclass": _dict_strings(cat("gt_subclass", np.int8), SUBCLASSES),
    }
    assert list(cols) == MATCHES.names
    return pa.table(cols)


def write_matches(tables: Iterable[pa.Table], path: Path) -> Path:
    """Write matches tables (MATCHES, string columns plain or dictionary-encoded), one row
    group or more each, atomically as one file.

    Written without the Arrow schema, so readers get exactly the MATCHES types (strings, not
    dictionaries) while the file keeps the dictionary encoding; lz4, dictionaries only where
    values repeat and statistics only on the key columns: ~3× faster than zstd with every
    default for millions of rows.
    """
    import os
    import tempfile

    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    writer = None
    try:
        for table in tables:
            if writer is None:
                writer = pq.ParquetWriter(
                    tmp, table.schema, compression="lz4", store_schema=False,
                    use_dictionary=_MATCHES_DICTIONARY, write_statistics=_MATCHES_STATISTICS)
            writer.write_table(table)
        if writer is None:
            pq.write_table(_MATCHES_ENCODED.empty_table(), tmp, store_schema=False)
        else:
            writer.close()
        os.replace(tmp, path)
    except BaseException:
        if writer is not None:
            writer.close()
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


_MATCHES_DICTIONARY = ["method", "sample_token", "class", "k", "threshold_m",
                       "final_threshold_m", "hypothesis", "instance_token", "pred_subclass",
                       "gt_subclass"]
_MATCHES_STATISTICS = ["method", "class", "k", "threshold_m", "final_threshold_m", "tp_det",
                       "tp_f", "ignored"]


# ----------------------------------------------------------------------------- workspace


def evaluate_workspace(data: Path, predictions: Path | pa.Table, *, split: str | None = "val",
                       classes: Sequence[str] = ("car", "pedestrian"),
                       ks: Sequence[int] = (1, 5), profile: Profile | str = Profile.PAPER,
                       horizon_steps: int = HORIZON_STEPS, allow_subset: bool = False,
                       sample_tokens: Sequence[str] | None = None,
                       out: Path | None = None, gt: GroundTruth | None = None) -> EvalResult:
    """Evaluate a predictions (or detections) table/file/folder against a prepared workspace.

    With `out`, writes out/metrics.parquet, out/matches.parquet and out/evaluate.json (the
    resolved config and an input summary), each atomically, after everything is computed.
    `gt` may be passed to reuse loaded ground truth (e.g. per-epoch validation).
    """
    from pipeline.io import check_writable_dir, write_json_atomic, write_parquet_atomic

    config = make_config(profile, classes, ks, horizon_steps)
    if out is not None:
        check_writable_dir(Path(out))
    t0 = time.perf_counter()
    if gt is None:
        gt = GroundTruth.from_workspace(Path(data))
    table = predictions if isinstance(predictions, pa.Table) else \
        read_predictions(Path(predictions))
    t_read = time.perf_counter() - t0
    result = evaluate(gt, table, config, split=split, allow_subset=allow_subset,
                      sample_tokens=sample_tokens)
    timings = result.summary["timings_s"]
    timings["load"] += t_read
    result.summary["data"] = str(data)
    result.summary["predictions"] = result.summary.get("predictions", {})
    result.summary["predictions_source"] = "<table>" if isinstance(predictions, pa.Table) \
        else str(predictions)
    if out is not None:
        out = Path(out)
        with timings("write"):
            write_parquet_atomic(result.metrics, out / "metrics.parquet")
            result.write_matches(out / "matches.parquet")
        write_json_atomic({"config": config, "summary": dict(
            result.summary, timings_s={k: round(v, 3) for k, v in timings.items()})},
            out / "evaluate.json")
    return result


__all__ = [
    "ClassConfig",
    "EvalConfig",
    "EvalResult",
    "GroundTruth",
    "Hypotheses",
    "IncompleteFuture",
    "MatchParts",
    "Profile",
    "Samples",
    "Timings",
    "TopKRule",
    "as_predictions",
    "average_precision",
    "boxes_overlap",
    "detections_to_predictions",
    "displacement_at_recall",
    "displacement_avg_recall",
    "evaluate",
    "evaluate_workspace",
    "greedy_match",
    "load_hypotheses",
    "make_config",
    "read_parquet",
    "read_predictions",
    "subclass_of",
    "write_matches",
]
