"""The table contract (docs/metric.md "Tables"). Every table fd writes or reads is declared
here, with the conversions between them that every stage shares.

Units are in column names (`_m`, `_s`, `_us`, `_rad`, `_mps`); coordinates are global
(nuScenes world frame) unless the name says otherwise.

Workspace layout (one folder per workspace):
    samples/<scene_name>.parquet, sweeps/..., gt_tracks/..., gt_boxes/...   (fd prepare)
    prepare.json                                                          (resolved config)
    detections/<method>.parquet, predictions/<method>.parquet
    eval/metrics.parquet, eval/matches.parquet, eval/evaluate.json        (fd evaluate)
    methods/<method>.parquet, method_settings/<method>.parquet     (every writer: `pipeline.methods`)

Value rules (`validate`, checked by every writer of `detections` / `predictions` and by every
reader of them and of submission JSON):
- every column is non-NULL except `vx_mps`, `vy_mps` (NULL = velocity unknown, as the devkit's
  NaN velocity); float values are finite (no NaN / ±inf) wherever they are not NULL;
- `w_m`, `l_m`, `h_m` > 0; `detection_id` ≥ 0; `hypothesis` ≥ 0; `step` in 0 … HORIZON_STEPS;
- `score`, `detection_score`, `forecast_score`: finite, any range (only their order matters to
  AP; nuscenes-devkit likewise checks only that a score is not NaN);
- `method`: `check_method_name`.

Coverage: a `detections` / `predictions` table covers every sample it has a row for, and every
sample token listed in its Parquet schema metadata under `COVERED_KEY` (a JSON list of
strings): the samples a method ran on, found nothing on or nothing fd evaluates there (a
submission sample with only `bus` boxes). `fd import`, `fd detect --simulated`, `fd infer`
write that list; `fd run-baselines` carries it from detections to predictions. Read it with
`listed_sample_tokens`. A folder of tables carries the list of its first file only.
"""

from __future__ import annotations

import enum
import json
import re
from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from pipeline.errors import FdInputError

HORIZON_STEPS = 6  # t … t+6 keyframes at 2 Hz = 3 s
NUM_STEPS = HORIZON_STEPS + 1
KEYFRAME_STEP_S = 0.5  # nominal keyframe spacing (2 Hz), used only where no later keyframe exists
MAX_BOXES_PER_SAMPLE = 500  # nuScenes detection cap: highest detection scores first


class ObjectClass(str, enum.Enum):
    CAR = "car"
    PEDESTRIAN = "pedestrian"



class Subclass(str, enum.Enum):
    STATIC = "static"
    LINEAR = "linear"
    NONLINEAR = "nonlinear"


SUBCLASSES = tuple(s.value for s in Subclass)  # code order of int8 subclass codes


# nuScenes category → fd class (docs/metric.md "Classes").
CATEGORY_TO_CLASS: dict[str, ObjectClass] = {
    "vehicle.car": ObjectClass.CAR,
    "human.pedestrian.adult": ObjectClass.PEDESTRIAN,
    "human.pedestrian.child": ObjectClass.PEDESTRIAN,
    "human.pedestrian.construction_worker": ObjectClass.PEDESTRIAN,
    "human.pedestrian.police_officer": ObjectClass.PEDESTRIAN,
}

_f64, _f32, _str = pa.float64(), pa.float32(), pa.string()
_MAT16 = pa.list_(pa.float64(), 16)

SAMPLES = pa.schema([
    ("sample_token", _str), ("scene_token", _str), ("scene_name", _str), ("split", _str),
    ("timestamp_us", pa.int64()), ("frame_idx", pa.int32()),
    ("prev_token", _str), ("next_token", _str),
    ("lidar_token", _str), ("lidar_path", _str),
    ("ego_x_m", _f64), ("ego_y_m", _f64), ("ego_z_m", _f64),
    ("ego_qw", _f64), ("ego_qx", _f64), ("ego_qy", _f64), ("ego_qz", _f64), ("ego_yaw_rad", _f64),
    ("lidar_x_m", _f64), ("lidar_y_m", _f64), ("lidar_z_m", _f64),
    ("lidar_qw", _f64), ("lidar_qx", _f64), ("lidar_qy", _f64), ("lidar_qz", _f64),
    ("lidar_to_global", _MAT16),  # row-major 4x4: keyframe LIDAR_TOP sensor frame → global
    ("num_sweeps", pa.int16()),  # sweep records present, keyframe included
    ("num_missing_sweeps", pa.int16()),  # requested sweeps whose file is absent
])

SWEEPS = pa.schema([
    ("sample_token", _str), ("sweep_idx", pa.int16()), ("sample_data_token", _str),
    ("lidar_path", _str), ("timestamp_us", pa.int64()),
    ("dt_s", _f32),  # keyframe time minus sweep time (≥ 0)
    ("sweep_to_keyframe", _MAT16),  # row-major 4x4: sweep sensor frame → keyframe sensor frame
])

GT_TRACKS = pa.schema([
    ("sample_token", _str), ("instance_token", _str), ("annotation_token", _str),
    ("category", _str), ("class", _str),
    ("num_lidar_pts", pa.int32()), ("num_radar_pts", pa.int32()), ("visibility", pa.int8()),
    ("ego_dist_m", _f64),  # BEV distance from the ego vehicle at this keyframe
    ("steps_available", pa.int8()),  # boxes on consecutive keyframes from t, capped at 7
    ("annotations_after", pa.int16()),  # annotations of this instance after t (uncapped)
    ("complete", pa.bool_()),  # steps_available == 7
    ("subclass", _str),  # static | linear | nonlinear; NULL when the future is incomplete
])

GT_BOXES = pa.schema([
    ("sample_token", _str), ("instance_token", _str), ("step", pa.int8()),
    ("annotation_token", _str), ("timestamp_us", pa.int64()),
    ("x_m", _f64), ("y_m", _f64), ("z_m", _f64),
    ("w_m", _f64), ("l_m", _f64), ("h_m", _f64), ("yaw_rad", _f64),
    ("vx_mps", _f64), ("vy_mps", _f64),  # NULL where nuscenes-devkit box_velocity is NaN
])

_BOX = [
    ("x_m", _f64), ("y_m", _f64), ("z_m", _f64),
    ("w_m", _f64), ("l_m", _f64), ("h_m", _f64), ("yaw_rad", _f64),
    ("vx_mps", _f64), ("vy_mps", _f64),
]

DETECTIONS = pa.schema(
    [("method", _str), ("sample_token", _str), ("detection_id", pa.int64()), ("class", _str)]
    + _BOX + [("score", _f64)]
)

PREDICTIONS = pa.schema(
    [("method", _str), ("sample_token", _str), ("detection_id", pa.int64()),
     ("hypothesis", pa.int16()), ("step", pa.int8()), ("class", _str)]
    + _BOX + [("detection_score", _f64), ("forecast_score", _f64)]
)

METRICS = pa.schema([
    ("method", _str), ("class", _str), ("subclass", _str), ("metric", _str),
    ("k", pa.int16()), ("threshold_m", _f64), ("final_threshold_m", _f64), ("value", _f64),
    # `fd evaluate --bootstrap B`: 95 % percentile interval and standard error over the
    # cluster resamples; NULL where not bootstrapped (docs/metric.md "Bootstrap intervals")
    ("ci_low", _f64), ("ci_high", _f64), ("se", _f64),
])

# `fd evaluate --bootstrap B` with several methods: value = method − versus of each
# threshold-averaged metrics row, with the interval of the paired differences
METRIC_DIFFERENCES = pa.schema([
    ("method", _str), ("versus", _str), ("class", _str), ("subclass", _str), ("metric", _str),
    ("k", pa.int16()), ("value", _f64), ("ci_low", _f64), ("ci_high", _f64), ("se", _f64),
])
# fd experiment's seeds (docs/metric.md "Seeds"): per group of training seeds (`method`) and
# metrics row, the mean (`value`) and sd over `seeds` seeds, the two-level bootstrap interval;
# SEED_DIFFERENCES: group − group, as METRIC_DIFFERENCES
SEED_METRICS = pa.schema([f for f in METRICS if f.name != "final_threshold_m"][:6] + [
    ("seeds", pa.int16()), ("value", _f64), ("sd", _f64), ("ci_low", _f64),
    ("ci_high", _f64), ("se", _f64)])
SEED_DIFFERENCES = METRIC_DIFFERENCES

MATCHES = pa.schema([
    ("method", _str), ("sample_token", _str), ("detection_id", pa.int64()), ("class", _str),
    ("k", pa.int16()), ("threshold_m", _f64), ("final_threshold_m", _f64),
    ("hypothesis", pa.int16()),  # the hypothesis evaluated for this detection
    ("detection_score", _f64), ("forecast_score", _f64),
    ("instance_token", _str),  # NULL for a false positive
    ("tp_det", pa.bool_()), ("tp_f", pa.bool_()), ("ignored", pa.bool_()),
    ("ade_m", _f64), ("fde_m", _f64), ("pred_subclass", _str), ("gt_subclass", _str),
])

# written by `fd train` as RUN/train_log.parquet (`fd query -w RUN "SELECT … FROM train_log"`)
TRAIN_LOG = pa.schema([
    ("epoch", pa.int32()), ("step", pa.int64()),  # global optimizer step after which it was logged
    ("split", _str),  # train | val
    ("metric", _str),  # loss, hm_loss, reg_loss, lr, samples_per_s, data_share, AP_det/<class>, …
    ("value", _f64),  # NULL when it could not be measured (the reason is in `note`)
    ("wall_s", _f64),  # seconds since the run started (this process)
    ("note", _str),  # why `value` is NULL (e.g. the per-epoch validation failed), else NULL
])

TABLES: dict[str, pa.Schema] = {
    "samples": SAMPLES, "sweeps": SWEEPS, "gt_tracks": GT_TRACKS, "gt_boxes": GT_BOXES,
    "detections": DETECTIONS, "predictions": PREDICTIONS,
    "metrics": METRICS, "metric_differences": METRIC_DIFFERENCES, "matches": MATCHES,
    "train_log": TRAIN_LOG,
}


METHOD_NAME_MAX = 100
_METHOD_NAME = re.compile(r"[A-Za-z0-9_+\-][A-Za-z0-9._+@\-]*")


def check_method_name(name: str) -> str:
    """Return `name` if it is a valid method name, else raise FdInputError.

    A method name becomes a file name (W/detections/<method>.parquet) and a `method` value:
    letters, digits and `._+-@` (`@`: fd experiment's seeds, `futuredet@s1`), not starting
    with a dot or `@`, 1 … METHOD_NAME_MAX characters
    (no `/`, no spaces: it can never name a path outside its folder).
    """
    if not isinstance(name, str) or not name:
        raise FdInputError("method name is empty")
    if len(name) > METHOD_NAME_MAX:
        raise FdInputError(f"method name has {len(name)} characters, at most "
                           f"{METHOD_NAME_MAX} allowed: {name[:40]!r}…")
    if not _METHOD_NAME.fullmatch(name):
        raise FdInputError(f"bad method name {name!r}: use letters, digits and ._+-@ "
                           "(not starting with a dot)")
    return name


COVERED_KEY = b"fd.covered_sample_tokens"


def with_covered_samples(table: pa.Table, tokens: Iterable[str]) -> pa.Table:
    """`table` with `tokens` (sorted, unique) recorded as its covered samples (`COVERED_KEY`
    in the schema metadata; other metadata kept)."""
    meta = dict(table.schema.metadata or {})
    meta[COVERED_KEY] = json.dumps(sorted(set(map(str, tokens)))).encode()
    return table.replace_schema_metadata(meta)


def listed_sample_tokens(table) -> list[str]:
    """The sample tokens recorded as covered by `table` (`COVERED_KEY`; [] when none are
    recorded or `table` is not a pyarrow Table). The samples of its rows are covered too.
    Raises FdInputError for a malformed record."""
    meta = getattr(getattr(table, "schema", None), "metadata", None) or {}
    raw = meta.get(COVERED_KEY)
    if raw is None:
        return []
    try:
        tokens = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        tokens = None
    if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
        raise FdInputError(f"table metadata {COVERED_KEY.decode()} is not a JSON list of "
                           "sample tokens")
    return tokens


def listed_sample_index(table, tokens: np.ndarray) -> np.ndarray:
    """(n,) int64 positions in `tokens` (the workspace's sample tokens) of the samples listed
    as covered by `table` (`listed_sample_tokens`). Raises FdInputError for a listed token
    not in `tokens`."""
    listed = listed_sample_tokens(table)
    if not listed:
        return np.zeros(0, np.int64)
    pos = {t: i for i, t in enumerate(np.asarray(tokens).tolist())}
    bad = [t for t in listed if t not in pos]
    if bad:
        raise FdInputError(f"predictions list {len(bad)} covered sample token(s) not in the "
                           f"workspace, e.g. {', '.join(bad[:3])}")
    return np.array([pos[t] for t in listed], np.int64)


# per table: the columns that may be NULL, and value rules (see the module docstring)
NULLABLE: dict[str, frozenset[str]] = {
    "detections": frozenset({"vx_mps", "vy_mps"}),
    "predictions": frozenset({"vx_mps", "vy_mps"}),
}
_POSITIVE = ("w_m", "l_m", "h_m")
_NON_NEGATIVE = ("detection_id", "hypothesis", "step")
_AT_MOST = {"step": HORIZON_STEPS}


def validate(table: pa.Table, schema: pa.Schema, name: str) -> pa.Table:
    """`conform(table, schema, name)`, then check the value rules of the contract (module
    docstring) for `detections` / `predictions` schemas; returns the conformed table (schema
    metadata kept). Raises FdInputError naming the column, the count and the first offending
    row (sample token, detection id)."""
    meta = table.schema.metadata
    t = conform(table, schema, name)
    kind = "predictions" if schema.equals(PREDICTIONS) else \
        "detections" if schema.equals(DETECTIONS) else None
    if kind is None:
        return t.replace_schema_metadata(meta)
    nullable = NULLABLE[kind]

    def where(bad: np.ndarray) -> str:
        i = int(np.flatnonzero(bad)[0])
        return (f"e.g. sample_token {t.column('sample_token')[i].as_py()}, detection_id "
                f"{t.column('detection_id')[i].as_py()}")

    for field in schema:
        col = t.column(field.name)
        null = np.asarray(col.is_null().to_numpy(zero_copy_only=False), bool)
        if field.name not in nullable and null.any():
            raise FdInputError(f"{name}: column {field.name} has {int(null.sum())} NULL "
                               f"value(s), {where(null)}")
        if field.name == "method":
            for m in col.unique().to_pylist():
                try:
                    check_method_name(m)
                except FdInputError as exc:
                    raise FdInputError(f"{name}: column method: {exc}") from None
            continue
        if not (pa.types.is_floating(field.type) or pa.types.is_integer(field.type)):
            continue
        vals = col.to_numpy(zero_copy_only=False).astype(np.float64)
        rules = [("NaN/inf", ~np.isfinite(vals) & ~null)]
        if field.name in _POSITIVE:
            rules.append(("≤ 0", (vals <= 0) & ~null))
        if field.name in _NON_NEGATIVE:
            rules.append(("negative", (vals < 0) & ~null))
        if field.name in _AT_MOST:
            rules.append((f"> {_AT_MOST[field.name]}", (vals > _AT_MOST[field.name]) & ~null))
        for what, bad in rules:
            if bad.any():
                raise FdInputError(f"{name}: column {field.name} has {int(bad.sum())} {what} "
                                   f"value(s), {where(bad)}")
    return t.replace_schema_metadata(meta)


def conform(table: pa.Table, schema: pa.Schema, name: str) -> pa.Table:
    """Check `table` has every column of `schema` with a castable type; return it cast to the
    schema's column order and types (extra columns kept at the end). Raises FdInputError."""
    missing = [f.name for f in schema if f.name not in table.column_names]
    if missing:
        raise FdInputError(f"{name}: missing column(s) {', '.join(missing)}")
    cols, fields = [], []
    for field in schema:
        col = table.column(field.name)
        if not col.type.equals(field.type):
            if _kind(col.type) != _kind(field.type):
                raise FdInputError(
                    f"{name}: column {field.name} has type {col.type}, expected {field.type}")
            try:
                col = col.cast(field.type)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise FdInputError(f"{name}: column {field.name}: {exc}") from exc
        cols.append(col)
        fields.append(field)
    for extra in table.column_names:
        if extra not in schema.names:
            cols.append(table.column(extra))
            fields.append(table.schema.field(extra))
    return pa.Table.from_arrays(cols, schema=pa.schema(fields))


def _kind(t: pa.DataType) -> str:
    if pa.types.is_floating(t) or pa.types.is_integer(t):
        return "number"
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return "string"
    if pa.types.is_boolean(t):
        return "bool"
    if pa.types.is_list(t) or pa.types.is_fixed_size_list(t):
        return "list"
    return str(t)


def empty(schema: pa.Schema) -> pa.Table:
    return schema.empty_table()


def mat16(m: np.ndarray) -> list[float]:
    """(4, 4) matrix → row-major list of 16 floats (for `*_to_*` columns)."""
    return [float(v) for v in np.asarray(m, dtype=np.float64).reshape(16)]


def mat44(col) -> np.ndarray:
    """A `_MAT16` column (or list of lists) → (N, 4, 4) float64."""
    if isinstance(col, (pa.ChunkedArray, pa.Array)):
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        return np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(-1, 4, 4)
    return np.asarray(col, dtype=np.float64).reshape(-1, 4, 4)


# string key columns of `predictions` / `detections` that readers may keep dictionary-encoded
PREDICTION_STRING_KEYS = ("method", "sample_token", "class")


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


def as_predictions(table: pa.Table) -> pa.Table:
    """Accept a `predictions` or a `detections` table; return a `predictions` table.

    Dictionary-encoded string key columns (`PREDICTION_STRING_KEYS`, as read with
    `pipeline.io.read_table(..., read_dictionary=PREDICTION_STRING_KEYS)`) stay encoded.
    Raises FdInputError.
    """
    kept = {}
    for name in PREDICTION_STRING_KEYS:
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
