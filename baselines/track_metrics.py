"""Tracking metrics of a tracks table: the nuScenes tracking submission and its evaluation.

`tracking_results` turns a TRACKS table (`baselines.tracking.TRACKS`) into the results of a
nuScenes tracking submission (`fd export --format nuscenes-tracking`: per sample token, boxes
with `tracking_id`, `tracking_name`, `tracking_score`; at most 500 a sample, highest score
first, as the devkit requires). `evaluate_tracks` scores it with nuscenes-devkit's own
`TrackingEval.evaluate` (tracking_nips_2019: AMOTA, AMOTP, MOTA, IDS, FRAG, recall, …), fed in
memory from fd's tables instead of a NuScenes database:

- ground truth: the split's gt_tracks rows of fd's classes with their step-0 gt_boxes, the
  instance token as tracking_id, dropped where the BEV distance to the sample's ego pose is
  ≥ the class range (car 50 m,
  pedestrian 40 m) or the box has no LiDAR and no radar point (the devkit's filter_eval_boxes;
  its bike-rack filter touches only bicycles and motorcycles, not fd classes);
- tracks: the same range filter on the BEV distance to the sample's ego pose;
- then the devkit's create_tracks steps (every keyframe of each scene, a track's score the
  mean of its rows' scores, `interpolate_tracks` on both) and `TrackingEval.evaluate` over
  fd's classes.

Wrapped, not reimplemented: the metric is then the devkit's by construction (its threshold
sweep, MOTAR, the motmetrics accumulator and its identity-switch and fragmentation counts),
and tests/test_track_metrics.py checks the in-memory inputs against a direct devkit run on the
real scene. The cost is the devkit's speed (pure-Python accumulation, minutes at nuScenes-val
size); tracking is evaluated once per tracks table, not in a training loop.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from baselines.tracking import TRACKS
from pipeline.classes import CLASSES
from pipeline.errors import FdInputError
from pipeline.formats import yaw_to_quaternion
from pipeline.schemas import METRICS

MAX_BOXES_PER_SAMPLE = 500
# metrics rows: the devkit's names, upper-cased (recall stays as the devkit writes it)
METRIC_NAMES = {"amota": "AMOTA", "amotp": "AMOTP", "recall": "recall", "motar": "MOTAR",
                "gt": "GT", "mota": "MOTA", "motp": "MOTP", "mt": "MT", "ml": "ML", "faf": "FAF",
                "tp": "TP", "fp": "FP", "fn": "FN", "ids": "IDS", "frag": "FRAG", "tid": "TID",
                "lgd": "LGD"}
MEAN_CLASS = "mean"  # the class column of the devkit's mean over fd's classes


def check_tracks(table: pa.Table, what: str = "table") -> pa.Table:
    """The TRACKS columns of `table`; a table without them (e.g. detections or predictions:
    no `track_id`) is one FdInputError."""
    missing = [c for c in TRACKS.names if c not in table.column_names]
    if missing:
        raise FdInputError(f"{what} is not a tracks table (no {', '.join(missing[:3])} column); "
                           "give the output of `fd track`")
    t = table.select(TRACKS.names)
    if t.column("track_id").null_count:
        raise FdInputError(f"{what}: {t.column('track_id').null_count} row(s) without a track_id")
    return t.cast(TRACKS)


def tracking_results(tracks: pa.Table, sample_tokens: list[str], *,
                     method: str | None = None) -> dict[str, list[dict[str, Any]]]:
    """TRACKS → {sample token: [submission box]} for every token of `sample_tokens` (empty lists
    where nothing was tracked), at most 500 boxes a sample (highest score first)."""
    t = check_tracks(tracks)
    methods = sorted(set(t.column("method").to_pylist()))
    if method is None and len(methods) > 1:
        raise FdInputError(f"the table holds several methods ({', '.join(methods)}); choose "
                           "one with --method")
    if method is not None:
        if method not in methods:
            raise FdInputError(f"method {method!r} not in the table; it holds "
                               f"{', '.join(methods) or 'none'}")
        t = t.filter(pc.equal(t.column("method"), method))
    known = set(sample_tokens)
    unknown = sorted(set(t.column("sample_token").to_pylist()) - known)
    if unknown:
        raise FdInputError(f"{len(unknown)} sample token(s) of the tracks are not in the split, "
                           f"e.g. {', '.join(unknown[:3])}")
    t = t.sort_by([("sample_token", "ascending"), ("score", "descending"),
                   ("detection_id", "ascending")])
    d = {c: t.column(c).to_numpy(zero_copy_only=False) for c in t.column_names}
    q = yaw_to_quaternion(d["yaw_rad"].astype(np.float64))
    out: dict[str, list[dict[str, Any]]] = {tok: [] for tok in dict.fromkeys(sample_tokens)}
    for i in range(t.num_rows):
        boxes = out[d["sample_token"][i]]
        if len(boxes) >= MAX_BOXES_PER_SAMPLE:
            continue
        vx, vy = d["vx_mps"][i], d["vy_mps"][i]
        boxes.append({
            "sample_token": d["sample_token"][i],
            "translation": [float(d["x_m"][i]), float(d["y_m"][i]), float(d["z_m"][i])],
            "size": [float(d["w_m"][i]), float(d["l_m"][i]), float(d["h_m"][i])],
            "rotation": [float(v) for v in q[i]],
            "velocity": [0.0 if not np.isfinite(vx) else float(vx),
                         0.0 if not np.isfinite(vy) else float(vy)],
            "tracking_id": str(int(d["track_id"][i])),
            "tracking_name": d["class"][i],
            "tracking_score": float(d["score"][i]),
        })
    return out


def tracking_submission(tracks: pa.Table, sample_tokens: list[str], *,
                        method: str | None = None) -> dict[str, Any]:
    """The nuScenes tracking submission document (meta + results)."""
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}
    return {"meta": meta, "results": tracking_results(tracks, sample_tokens, method=method)}


def _config():
    from nuscenes.eval.common.config import config_factory

    cfg = config_factory("tracking_nips_2019")
    cfg.class_names = list(CLASSES)
    return cfg


def _scene_tracks(boxes: dict[str, list], samples: pa.Table, gt: bool) -> dict:
    """The devkit's create_tracks on fd's samples: scene token → {timestamp: [TrackingBox]}
    over every keyframe of the scenes (frame order), scores averaged per track (not gt), then
    interpolate_tracks."""
    from nuscenes.eval.tracking.loaders import interpolate_tracks

    s = samples.sort_by([("scene_token", "ascending"), ("frame_idx", "ascending")])
    tracks: dict = defaultdict(lambda: defaultdict(list))
    for tok, scene, ts in zip(s.column("sample_token").to_pylist(),
                              s.column("scene_token").to_pylist(),
                              s.column("timestamp_us").to_pylist()):
        tracks[scene][ts] = boxes.get(tok, [])
    if not gt:
        for scene_tracks in tracks.values():
            scores = defaultdict(list)
            for bs in scene_tracks.values():
                for b in bs:
                    scores[b.tracking_id].append(b.tracking_score)
            mean = {k: np.mean(v) for k, v in scores.items()}
            for bs in scene_tracks.values():
                for b in bs:
                    b.tracking_score = mean[b.tracking_id]
    for scene in list(tracks):
        tracks[scene] = interpolate_tracks(tracks[scene])
        if not gt:
            tracks[scene] = defaultdict(list, sorted(tracks[scene].items(), key=lambda kv: kv[0]))
    return tracks


def _gt_boxes(samples: pa.Table, gt_tracks: pa.Table, gt_boxes: pa.Table, cfg) -> dict:
    from nuscenes.eval.tracking.data_classes import TrackingBox

    tokens = samples.column("sample_token").combine_chunks()
    tr = gt_tracks.filter(pc.and_(pc.is_in(gt_tracks.column("sample_token"), value_set=tokens),
                                  pc.is_in(gt_tracks.column("class"),
                                           value_set=pa.array(CLASSES))))
    b0 = gt_boxes.filter(pc.equal(gt_boxes.column("step"), 0))
    cols = ["sample_token", "instance_token", "class", "num_lidar_pts", "num_radar_pts"]
    j = tr.select(cols).join(b0.select(["sample_token", "instance_token", "x_m", "y_m", "z_m",
                                        "w_m", "l_m", "h_m", "yaw_rad", "vx_mps", "vy_mps"]),
                             ["sample_token", "instance_token"], join_type="inner")
    d = j.to_pydict()
    ego = _ego(samples)
    e = np.array([ego[tok] for tok in d["sample_token"]], np.float64).reshape(-1, 3)
    rel = np.stack([d["x_m"], d["y_m"], d["z_m"]], 1).astype(np.float64).reshape(-1, 3) - e
    rng = np.array([cfg.class_range[c] for c in d["class"]], np.float64)
    pts = np.asarray(d["num_lidar_pts"], np.int64) + np.asarray(d["num_radar_pts"], np.int64)
    keep = (np.hypot(rel[:, 0], rel[:, 1]) < rng) & (pts != 0)
    q = yaw_to_quaternion(np.asarray(d["yaw_rad"], np.float64))
    out: dict[str, list] = defaultdict(list)
    for i in np.nonzero(keep)[0]:
        v = [0.0 if d[c][i] is None else d[c][i] for c in ("vx_mps", "vy_mps")]
        out[d["sample_token"][i]].append(TrackingBox(
            sample_token=d["sample_token"][i],
            translation=(d["x_m"][i], d["y_m"][i], d["z_m"][i]),
            size=(d["w_m"][i], d["l_m"][i], d["h_m"][i]), rotation=tuple(q[i]),
            velocity=tuple(v), ego_translation=tuple(rel[i]), num_pts=int(pts[i]),
            tracking_id=d["instance_token"][i],
            tracking_name=d["class"][i], tracking_score=-1.0))
    return out


def _ego(samples: pa.Table) -> dict[str, tuple[float, float, float]]:
    """Sample token → the ego pose's global position (the devkit's add_center_dist origin)."""
    return {t: (x, y, z) for t, x, y, z in zip(
        *(samples.column(c).to_pylist() for c in ("sample_token", "ego_x_m", "ego_y_m",
                                                   "ego_z_m")))}


def _pred_boxes(results: dict[str, list], samples: pa.Table, cfg) -> dict:
    from nuscenes.eval.tracking.data_classes import TrackingBox

    ego = _ego(samples)
    out: dict[str, list] = {}
    for tok, boxes in results.items():
        kept = []
        for content in boxes:
            b = TrackingBox.deserialize(content)
            b.ego_translation = tuple(np.asarray(b.translation) - np.asarray(ego[tok]))
            if b.ego_dist < cfg.class_range[b.tracking_name]:
                kept.append(b)
        out[tok] = kept
    return out


def evaluate_tracks(tracks: pa.Table, samples: pa.Table, gt_tracks: pa.Table,
                    gt_boxes: pa.Table, split: str) -> tuple[pa.Table, dict]:
    """TRACKS (one or more methods) on the samples of `split` → (METRICS rows: one per method,
    class (car, pedestrian, and `mean` for the devkit's mean over them), metric; subclass
    `all`, k / thresholds NULL; a summary per method)."""
    from nuscenes.eval.tracking.evaluate import TrackingEval

    t = check_tracks(tracks)
    s = samples.filter(pc.equal(samples.column("split"), split))
    if s.num_rows == 0:
        raise FdInputError(f"split {split!r} has no samples in the workspace")
    tokens = s.column("sample_token").to_pylist()
    cfg = _config()
    rows, summary = [], {}
    methods = sorted(set(t.column("method").to_pylist()))
    if not methods:
        raise FdInputError("the tracks table is empty")
    gt = _scene_tracks(_gt_boxes(s, gt_tracks, gt_boxes, cfg), s, gt=True)
    for method in methods:
        results = tracking_results(t, tokens, method=method)
        ev = TrackingEval.__new__(TrackingEval)
        ev.cfg, ev.verbose, ev.output_dir, ev.render_classes = cfg, False, None, None
        ev.tracks_gt = _copy_tracks(gt)
        ev.tracks_pred = _scene_tracks(_pred_boxes(results, s, cfg), s, gt=False)
        metrics, _ = ev.evaluate()
        for name, label in METRIC_NAMES.items():
            for cls in CLASSES:
                rows.append(_row(method, cls, label, metrics.label_metrics[name][cls]))
            rows.append(_row(method, MEAN_CLASS, label, metrics.compute_metric(name, "all")))
        summary[method] = {"boxes": sum(len(v) for v in results.values()),
                           "amota": metrics.compute_metric("amota", "all")}
    return pa.Table.from_pylist(rows, schema=METRICS), summary


def _copy_tracks(tracks: dict) -> dict:
    """A copy of the per-scene dicts (the devkit's evaluation does not change the boxes)."""
    return {scene: defaultdict(list, {ts: list(bs) for ts, bs in st.items()})
            for scene, st in tracks.items()}


def _row(method: str, cls: str, metric: str, value: float) -> dict:
    return {"method": method, "class": cls, "subclass": "all", "metric": metric, "k": None,
            "threshold_m": None, "final_threshold_m": None,
            "value": float(value) if value is not None else None}
