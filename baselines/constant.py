"""Constant-position (CP), stationary-only CP ("cp-static") and constant-velocity (CV) baselines.

Each baseline maps every detection to one forecast (hypothesis 0) of `NUM_STEPS` boxes, step 0
being the detection itself. Definitions:

- `cp`: the detected box repeated at every step (velocity kept as detected).
- `cp-static`: the paper's gaming variant (Table 1, §"Metric breakdown"): `cp`, reported only for
  detections judged stationary: the detection's box shifted by its velocity × Δt₆ (the real time
  to the 6th next keyframe) still overlaps the unshifted box (BEV IoU > `static_min_iou`, 0 by
  default) — i.e. "the final position overlaps the initial position", the motion-subclass rule
  of the paper applied to the CV trajectory. For a 4.5 m car over 3 s this is a speed threshold of
  about 1.5 m/s along its heading (0.25 m/s for a 0.75 m pedestrian). Moving detections are dropped.
- `cv`: position at step k = (x, y) + (vx, vy) · Δt_k, where Δt_k is the real keyframe offset
  (timestamp of the k-th next sample of the scene minus the current one, following next_token:
  `pipeline.keyframes`, the rule the evaluator uses); where the scene ends before t+k,
  Δt_k = `fallback_dt_s` × k (by default `schemas.KEYFRAME_STEP_S`, 0.5 s, the nuScenes 2 Hz
  keyframe spacing). z, size, yaw and velocity are kept. A NULL/NaN velocity counts as zero.

- `cv-multi`: five constant-velocity hypotheses, the detection's velocity scaled by
  `CV_MULTI_SCALES` = 1.0, 1.2, 1.4, 0.8, 0.6, ranked in that order (hypotheses 0 … 4): the
  end-to-end forecasting baseline of the FutureDet authors' later LT3D work, a fair K = 5
  reference for multi-hypothesis methods. Its K = 1 forecast is `cv`'s.

Scores: `forecast_score` = `detection_score` = the detection's `score` for every hypothesis
("high confidence" in cp-static is the stationarity filter itself; a monotone rescaling of
scores would not change any AP); cv-multi's equal forecast scores rank by hypothesis index
(docs/metric.md "Top-K").

Method naming rule: the `method` column is `<detections method>+<baseline>`, e.g. `simdet+cv`,
so results of the same baseline on different detectors never collide.

The detections read are validated against the table contract (`pipeline.schemas.validate`), so
are the predictions written; the predictions cover (`schemas.COVERED_KEY`) every sample the
detections cover, whether or not a baseline keeps a detection there.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from baselines.tracking import tracks_as_detections
from pipeline.errors import FdInputError
from pipeline.geometry import bev_iou
from pipeline.io import read_table, to_jsonable, write_json_atomic, write_parquet_atomic
from pipeline.keyframes import keyframe_offsets, next_indices
from pipeline.methods import Provenance, table_method
from pipeline.schemas import (
    DETECTIONS,
    HORIZON_STEPS,
    KEYFRAME_STEP_S,
    NUM_STEPS,
    PREDICTIONS,
    SAMPLES,
    check_method_name,
    conform,
    listed_sample_tokens,
    validate,
    with_covered_samples,
)
from pipeline.workspace import Workspace, resolve_table


class Baseline(str, enum.Enum):
    CP = "cp"
    CP_STATIC = "cp-static"
    CV = "cv"
    CV_MULTI = "cv-multi"


CV_MULTI_SCALES = (1.0, 1.2, 1.4, 0.8, 0.6)  # velocity scale of hypotheses 0 … 4


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Resolved options of `run_baselines` (written beside the output)."""

    fallback_dt_s: float = KEYFRAME_STEP_S  # per-step offset where the scene ends before t+6
    static_min_iou: float = 0.0  # cp-static keeps a detection iff IoU(box, box + v·Δt₆) > this


def baseline_method_name(detections_method: str, baseline: Baseline) -> str:
    """The `method` value of a baseline's predictions: `<detections method>+<baseline>`.
    Raises FdInputError when that is not a valid method name."""
    return check_method_name(f"{detections_method}+{Baseline(baseline).value}")


def parse_baselines(text: str) -> list[Baseline]:
    """"cp,cv" → [Baseline.CP, Baseline.CV]; raises FdInputError for an unknown name."""
    out = []
    for name in (t.strip() for t in text.split(",")):
        if not name:
            continue
        try:
            b = Baseline(name)
        except ValueError:
            raise FdInputError(f"unknown baseline {name!r}; choose from "
                               + ", ".join(b.value for b in Baseline)) from None
        if b not in out:
            out.append(b)
    if not out:
        raise FdInputError("no baseline given (e.g. --methods cp,cp-static,cv)")
    return out


def _num(table: pa.Table, name: str) -> np.ndarray:
    """Float column → (N,) float64 with NULL/NaN as 0."""
    col = table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
    return np.nan_to_num(col, nan=0.0)


def run_baselines(detections: pa.Table, samples: pa.Table, methods: Sequence[Baseline],
                  config: BaselineConfig = BaselineConfig()) -> pa.Table:
    """Detections (DETECTIONS schema) + their samples → one PREDICTIONS table, all methods.

    Rows are sorted by (method, sample_token, detection_id, hypothesis, step); every detection
    yields NUM_STEPS rows per hypothesis (one, five for cv-multi). Raises FdInputError when a detection's sample is not in `samples` or
    the detections break the table contract (`schemas.validate`).
    """
    det = validate(detections, DETECTIONS, "detections")
    det = det.select(DETECTIONS.names)
    for m in det.column("method").unique().to_pylist():
        for baseline in methods:
            baseline_method_name(m, baseline)
    samples = conform(samples, SAMPLES, "samples")
    tokens = samples.column("sample_token").to_pylist()
    dt_all, _ = keyframe_offsets(next_indices(tokens, samples.column("next_token").to_pylist()),
                                 samples.column("timestamp_us").to_numpy(), HORIZON_STEPS,
                                 config.fallback_dt_s)
    pos = pc.index_in(det.column("sample_token"), value_set=pa.array(tokens, pa.string()))
    if pos.null_count:
        bad = pc.filter(det.column("sample_token"), pc.is_null(pos)).unique()
        raise FdInputError(f"detections reference {len(bad)} sample(s) not in the samples table, "
                           f"e.g. {bad[0].as_py()}")
    dt = dt_all[pos.to_numpy()]  # (N, NUM_STEPS)
    n = det.num_rows
    x, y = _num(det, "x_m"), _num(det, "y_m")
    vx, vy = _num(det, "vx_mps"), _num(det, "vy_mps")
    w, l, yaw = _num(det, "w_m"), _num(det, "l_m"), _num(det, "yaw_rad")

    parts = []
    for baseline in methods:
        baseline = Baseline(baseline)
        if baseline is Baseline.CP_STATIC:
            moved = (x + vx * dt[:, -1], y + vy * dt[:, -1], w, l, yaw)
            keep = bev_iou((x, y, w, l, yaw), moved) > config.static_min_iou
        else:
            keep = np.ones(n, dtype=bool)
        idx = np.nonzero(keep)[0]
        scales = np.asarray(CV_MULTI_SCALES if baseline is Baseline.CV_MULTI else (1.0,))
        rows = np.repeat(np.repeat(idx, scales.size), NUM_STEPS)
        hyp = np.tile(np.repeat(np.arange(scales.size, dtype=np.int16), NUM_STEPS), idx.size)
        step = np.tile(np.arange(NUM_STEPS, dtype=np.int8), idx.size * scales.size)
        sub = det.take(pa.array(rows, pa.int64()))
        if baseline in (Baseline.CV, Baseline.CV_MULTI):
            t = dt[rows, step] * scales[hyp]
            px, py = x[rows] + vx[rows] * t, y[rows] + vy[rows] * t
        else:
            px, py = x[rows], y[rows]
        # same string as baseline_method_name(), built column-wise
        names = pc.binary_join_element_wise(sub.column("method"), baseline.value, "+")
        score = sub.column("score")
        cols = {
            "method": names,
            "sample_token": sub.column("sample_token"),
            "detection_id": sub.column("detection_id"),
            "hypothesis": pa.array(hyp),
            "step": pa.array(step),
            "class": sub.column("class"),
            "x_m": pa.array(px), "y_m": pa.array(py),
            **{c: sub.column(c) for c in ("z_m", "w_m", "l_m", "h_m", "yaw_rad")},
            "vx_mps": pa.array(vx[rows] * scales[hyp]), "vy_mps": pa.array(vy[rows] * scales[hyp]),
            "detection_score": score, "forecast_score": score,
        }
        parts.append(pa.table({k: cols[k] for k in PREDICTIONS.names}).cast(PREDICTIONS))
    out = pa.concat_tables(parts) if parts else PREDICTIONS.empty_table()
    return out.sort_by([("method", "ascending"), ("sample_token", "ascending"),
                        ("detection_id", "ascending"), ("hypothesis", "ascending"),
                        ("step", "ascending")])


def write_baselines(workspace: Path, detections: str | None, methods: Sequence[Baseline],
                    out: Path | None = None, split: str | None = None,
                    config: BaselineConfig = BaselineConfig(), tracks: str | None = None,
                    provenance: Provenance | None = None) -> tuple[Path, pa.Table]:
    """Read W's samples and the detections (or, with `tracks`, a TRACKS table whose velocities
    come from the tracks: `baselines.tracking.tracks_as_detections`), run the baselines, write
    `out` atomically.

    Exactly one of `detections` / `tracks` (NAME_OR_PATH). `out` defaults to
    W/predictions/<input stem>-baselines.parquet; the resolved config is written beside it as
    <out stem>.json. `split` keeps the detections of that split's samples. Records the
    methods rows (`pipeline.methods`, as `provenance` says). Returns (out path, predictions
    table).
    """
    if (detections is None) == (tracks is None):
        raise FdInputError("give exactly one of --detections or --tracks")
    ws = Workspace(Path(workspace))
    record = (provenance or Provenance()).recorder(ws.root)
    samples = ws.read("samples")
    if tracks is not None:
        src = resolve_table(ws.root, "tracks", tracks)
        raw = read_table(src, "tracks")
        det = with_covered_samples(tracks_as_detections(raw, samples),
                                   listed_sample_tokens(raw))
    else:
        src = resolve_table(ws.root, "detections", detections)
        det = raw = read_table(src, "detections")
    source_method = table_method(raw, src)
    det = validate(det, DETECTIONS, f"detections {src}")
    if split is not None:
        splits = set(samples.column("split").to_pylist())
        if split not in splits:
            raise FdInputError(f"split {split!r} not in the workspace (has: "
                               + ", ".join(sorted(map(str, splits))) + ")")
        in_split = pc.filter(samples.column("sample_token"), pc.equal(samples.column("split"), split))
        det = det.filter(pc.is_in(det.column("sample_token"), value_set=in_split.combine_chunks()))
    covered = set(listed_sample_tokens(det)) | set(det.column("sample_token").unique().to_pylist())
    if split is not None:
        covered &= set(in_split.to_pylist())
    preds = run_baselines(det, samples, methods, config)
    preds = with_covered_samples(validate(preds, PREDICTIONS, "predictions"), covered)
    if out is None:
        out = ws.root / "predictions" / f"{src.stem}-baselines.parquet"
    out = Path(out)
    write_parquet_atomic(preds, out)
    write_json_atomic({
        "command": "run-baselines", "workspace": str(ws.root),
        **({"tracks": str(src)} if tracks is not None else {"detections": str(src)}),
        "methods": [Baseline(m).value for m in methods], "split": split, "config": config,
        "method_naming": "<detections method>+<baseline>",
        "forecast_score": "= detection_score (every hypothesis)",
    }, out.with_suffix(".json"))
    names = preds.column("method").unique().to_pylist() or \
        [f"{source_method}+{Baseline(m).value}" for m in methods]
    record(names, producer="run-baselines", kind="predictions", output=out,
           config={**to_jsonable(config), "baselines": [Baseline(m).value for m in methods],
                   "split": split}, source=src, source_method=source_method)
    return out, preds
