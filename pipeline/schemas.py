"""The table contract (docs/metric.md "Tables"). Every table fd writes or reads is declared
here, with the conversions between them that every stage shares.

Units are in column names (`_m`, `_s`, `_us`, `_rad`, `_mps`); coordinates are global
(nuScenes world frame) unless the name says otherwise.

Workspace layout (one folder per workspace):
    samples/<scene_name>.parquet, sweeps/..., gt_tracks/..., gt_boxes/...   (fd prepare)
    prepare.json                                                          (resolved config)
    detections/<method>.parquet, predictions/<method>.parquet
    eval/metrics.parquet, eval/matches.parquet, eval/evaluate.json        (fd evaluate)
"""

from __future__ import annotations

import enum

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
])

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
    ("value", _f64), ("wall_s", _f64),  # seconds since the run started (this process)
])

TABLES: dict[str, pa.Schema] = {
    "samples": SAMPLES, "sweeps": SWEEPS, "gt_tracks": GT_TRACKS, "gt_boxes": GT_BOXES,
    "detections": DETECTIONS, "predictions": PREDICTIONS,
    "metrics": METRICS, "matches": MATCHES, "train_log": TRAIN_LOG,
}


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
