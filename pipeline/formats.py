"""Submission formats ↔ fd tables: `fd import` and `fd export`.

- nuscenes-json: the nuScenes detection submission that nuscenes-devkit evaluates,
  {"meta": {...}, "results": {sample_token: [{translation, size (w, l, h), rotation
  (w, x, y, z), velocity (vx, vy), detection_name, detection_score, attribute_name}]}}.
  Imported as a `detections` table (detection_id = position in the sample's list).
- futuredet-json: the reference implementation's forecast results: the same layout, each box
  with `forecast_boxes` (one box per step t … t+6), `forecast_score` and `forecast_id` (boxes
  sharing a forecast_id in a sample are hypotheses of one detection). Imported as `predictions`.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.geometry import yaw_from_quaternion
from pipeline.io import write_bytes_atomic
from pipeline.schemas import (
    DETECTIONS,
    MAX_BOXES_PER_SAMPLE,
    NUM_STEPS,
    PREDICTIONS,
    ObjectClass,
    as_predictions,
)

_CLASSES = {c.value for c in ObjectClass}


class Format(str, enum.Enum):
    NUSCENES_JSON = "nuscenes-json"
    FUTUREDET_JSON = "futuredet-json"


def _load(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FdInputError(f"file not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FdInputError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("results"), dict):
        raise FdInputError(f"{path}: expected an object with a 'results' mapping "
                           "sample_token → list of boxes")
    return doc


def _box_fields(box: dict, where: str) -> tuple:
    try:
        x, y, z = (float(v) for v in box["translation"])
        w, l, h = (float(v) for v in box["size"])
        qw, qx, qy, qz = (float(v) for v in box["rotation"])
        vel = box.get("velocity") or (np.nan, np.nan)
        vx, vy = float(vel[0]), float(vel[1])
    except (KeyError, TypeError, ValueError) as exc:
        raise FdInputError(f"{where}: bad box ({exc!r})") from exc
    yaw = float(yaw_from_quaternion(qw, qx, qy, qz))
    return x, y, z, w, l, h, yaw, vx, vy


def read_nuscenes_json(path: Path, method: str) -> tuple[pa.Table, dict]:
    """nuScenes detection submission → (`detections` table, summary). Boxes of classes other
    than car / pedestrian are skipped (counted in the summary)."""
    doc = _load(path)
    cols: dict[str, list] = {f.name: [] for f in DETECTIONS}
    skipped: dict[str, int] = {}
    for token, boxes in doc["results"].items():
        if not isinstance(boxes, list):
            raise FdInputError(f"{path}: results[{token}] is not a list")
        for i, box in enumerate(boxes):
            name = box.get("detection_name")
            if name not in _CLASSES:
                skipped[str(name)] = skipped.get(str(name), 0) + 1
                continue
            vals = _box_fields(box, f"{path}: results[{token}][{i}]")
            cols["method"].append(method)
            cols["sample_token"].append(token)
            cols["detection_id"].append(i)
            cols["class"].append(name)
            for key, v in zip(("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad", "vx_mps",
                               "vy_mps"), vals):
                cols[key].append(None if key.startswith("v") and np.isnan(v) else v)
            cols["score"].append(float(box.get("detection_score", np.nan)))
    table = pa.Table.from_pydict(cols, schema=DETECTIONS)
    return table, {"samples": len(doc["results"]), "boxes": table.num_rows,
                   "skipped_classes": skipped}


def read_futuredet_json(path: Path, method: str) -> tuple[pa.Table, dict]:
    """FutureDet forecast results → (`predictions` table, summary).

    Each box is one hypothesis; boxes with the same `forecast_id` in a sample form one
    detection (without forecast_id every box is its own detection). Hypotheses are numbered
    by forecast_score, highest first. Steps come from `forecast_boxes` (all must have the same
    length, at most 7).
    """
    doc = _load(path)
    cols: dict[str, list] = {f.name: [] for f in PREDICTIONS}
    skipped: dict[str, int] = {}
    n_steps = None
    for token, boxes in doc["results"].items():
        if not isinstance(boxes, list):
            raise FdInputError(f"{path}: results[{token}] is not a list")
        groups: dict = {}
        for i, box in enumerate(boxes):
            name = box.get("detection_name")
            if name not in _CLASSES:
                skipped[str(name)] = skipped.get(str(name), 0) + 1
                continue
            gid = box.get("forecast_id", f"#{i}")
            groups.setdefault(gid, []).append(i)
        for det_id, (gid, members) in enumerate(groups.items()):
            fs = [float(boxes[i].get("forecast_score", boxes[i].get("detection_score", 0.0)))
                  for i in members]
            ranked = [m for _, m in sorted(zip((-f for f in fs), members))]
            for hyp, i in enumerate(ranked):
                box = boxes[i]
                where = f"{path}: results[{token}][{i}]"
                steps = box.get("forecast_boxes") or [box]
                if n_steps is None:
                    n_steps = len(steps)
                    if n_steps > NUM_STEPS:
                        raise FdInputError(f"{where}: {n_steps} forecast_boxes, at most "
                                           f"{NUM_STEPS} supported")
                if len(steps) != n_steps:
                    raise FdInputError(f"{where}: {len(steps)} forecast_boxes, expected "
                                       f"{n_steps} like the first box")
                for k, sb in enumerate(steps):
                    vals = _box_fields(sb, f"{where}.forecast_boxes[{k}]")
                    cols["method"].append(method)
                    cols["sample_token"].append(token)
                    cols["detection_id"].append(det_id)
                    cols["hypothesis"].append(hyp)
                    cols["step"].append(k)
                    cols["class"].append(box["detection_name"])
                    for key, v in zip(("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad",
                                       "vx_mps", "vy_mps"), vals):
                        cols[key].append(None if key.startswith("v") and np.isnan(v) else v)
                    cols["detection_score"].append(float(box.get("detection_score", np.nan)))
                    cols["forecast_score"].append(float(box.get("forecast_score",
                                                                box.get("detection_score",
                                                                        np.nan))))
    table = pa.Table.from_pydict(cols, schema=PREDICTIONS)
    return table, {"samples": len(doc["results"]), "rows": table.num_rows,
                   "steps": n_steps or 0, "skipped_classes": skipped}


def yaw_to_quaternion(yaw: np.ndarray) -> np.ndarray:
    """(N,) yaw about +z → (N, 4) quaternions w, x, y, z."""
    yaw = np.asarray(yaw, np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)],
                    -1)


def to_nuscenes_json(table: pa.Table, sample_tokens: Sequence[str], *, method: str | None = None,
                     max_boxes: int = MAX_BOXES_PER_SAMPLE) -> dict:
    """Step-0 boxes of the rank-0 hypothesis of each detection → a nuScenes submission dict
    with every token of `sample_tokens` (empty lists where nothing was detected) and at most
    `max_boxes` boxes per sample (highest detection score first)."""
    t = as_predictions(table)
    methods = sorted(set(t.column("method").to_pylist()))
    if method is None:
        if len(methods) > 1:
            raise FdInputError(f"the table holds several methods ({', '.join(methods)}); "
                               "choose one with --method")
    elif method not in methods:
        raise FdInputError(f"method {method!r} not in the table; it holds "
                           f"{', '.join(methods) or 'none'}")
    d = t.to_pydict()
    n = t.num_rows
    keep = [i for i in range(n) if d["step"][i] == 0 and (method is None or d["method"][i] == method)]
    # rank-0 hypothesis per detection: highest forecast score, then lowest hypothesis id
    best: dict = {}
    for i in keep:
        key = (d["sample_token"][i], d["detection_id"][i])
        rank = (-d["forecast_score"][i], d["hypothesis"][i])
        if key not in best or rank < best[key][0]:
            best[key] = (rank, i)
    tokens = list(dict.fromkeys(sample_tokens))
    known = set(tokens)
    unknown = sorted({k[0] for k in best} - known)
    if unknown:
        raise FdInputError(f"{len(unknown)} sample token(s) of the table are not in the split, "
                           f"e.g. {', '.join(unknown[:3])}")
    results: dict[str, list] = {tok: [] for tok in tokens}
    rows = sorted((i for _, i in best.values()), key=lambda i: -d["detection_score"][i])
    for i in rows:
        tok = d["sample_token"][i]
        if len(results[tok]) >= max_boxes:
            continue
        q = yaw_to_quaternion(np.array([d["yaw_rad"][i]]))[0]
        vx, vy = d["vx_mps"][i], d["vy_mps"][i]
        results[tok].append({
            "sample_token": tok,
            "translation": [d["x_m"][i], d["y_m"][i], d["z_m"][i]],
            "size": [d["w_m"][i], d["l_m"][i], d["h_m"][i]],
            "rotation": [float(v) for v in q],
            "velocity": [0.0 if vx is None else vx, 0.0 if vy is None else vy],
            "detection_name": d["class"][i],
            "detection_score": d["detection_score"][i],
            "attribute_name": "",
        })
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}
    return {"meta": meta, "results": results}


def write_nuscenes_json(table: pa.Table, sample_tokens: Sequence[str], path: Path, *,
                        method: str | None = None) -> dict:
    """Write `to_nuscenes_json(...)` atomically to `path`; returns a summary."""
    doc = to_nuscenes_json(table, sample_tokens, method=method)
    write_bytes_atomic(json.dumps(doc).encode(), Path(path))
    return {"samples": len(doc["results"]),
            "boxes": sum(len(v) for v in doc["results"].values())}


__all__ = [
    "Format",
    "read_futuredet_json",
    "read_nuscenes_json",
    "to_nuscenes_json",
    "write_nuscenes_json",
    "yaw_to_quaternion",
]
