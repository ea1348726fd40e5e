"""Submission formats ↔ fd tables: `fd import` and `fd export`.

- nuscenes-json: the nuScenes detection submission that nuscenes-devkit evaluates,
  {"meta": {...}, "results": {sample_token: [{translation, size (w, l, h), rotation
  (w, x, y, z), velocity (vx, vy), detection_name, detection_score, attribute_name}]}}.
  Imported as a `detections` table (detection_id = position in the sample's list).
- futuredet-json: the reference implementation's forecast results: the same layout, each box
  with `forecast_boxes` (one box per step t … t+6), `forecast_score` and `forecast_id` (boxes
  sharing a forecast_id in a sample are hypotheses of one detection). Imported as `predictions`.

Both readers validate what they read (`pipeline.schemas.validate`: finite coordinates, sizes > 0,
a `detection_score` on every box, a rotation quaternion of non-zero finite norm) and record every
sample token of `results` as covered (`schemas.with_covered_samples`), boxes or not.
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
from pipeline.io import write_bytes_atomic, write_json_atomic, write_parquet_atomic
from pipeline.methods import Provenance
from pipeline.schemas import (
    DETECTIONS,
    MAX_BOXES_PER_SAMPLE,
    NUM_STEPS,
    PREDICTIONS,
    ObjectClass,
    as_predictions,
    check_method_name,
    listed_sample_tokens,
    validate,
    with_covered_samples,
)
from pipeline.workspace import Workspace

_CLASSES = {c.value for c in ObjectClass}


class Format(str, enum.Enum):
    NUSCENES_JSON = "nuscenes-json"
    FUTUREDET_JSON = "futuredet-json"
    NUSCENES_TRACKING = "nuscenes-tracking"  # export only (baselines.track_metrics)


def _load(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FdInputError(f"file not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FdInputError(f"{path}: not valid JSON ({exc})") from exc
    except RecursionError:
        raise FdInputError(f"{path}: JSON nested too deeply") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("results"), dict):
        raise FdInputError(f"{path}: expected an object with a 'results' mapping "
                           "sample_token → list of boxes")
    return doc


class _Problems:
    """Per-box problems the table contract cannot see (a missing score, a zero quaternion),
    counted over the whole file and reported once with the first offending box."""

    def __init__(self):
        self.seen: dict[str, tuple[int, str]] = {}

    def add(self, what: str, where: str) -> None:
        n, first = self.seen.get(what, (0, where))
        self.seen[what] = (n + 1, first)

    def raise_any(self) -> None:
        for what, (n, first) in self.seen.items():
            raise FdInputError(f"{n} box(es) with {what}, e.g. {first}")


def _box(box, where: str) -> dict:
    if not isinstance(box, dict):
        raise FdInputError(f"{where}: a box must be an object, got {type(box).__name__}")
    return box


def _box_fields(box: dict, where: str, problems: _Problems | None = None) -> tuple:
    """One box → (x, y, z, w, l, h, yaw, vx, vy); NaN velocity where absent. A rotation of
    zero or non-finite norm is counted in `problems` (yaw NaN then)."""
    try:
        x, y, z = (float(v) for v in box["translation"])
        w, l, h = (float(v) for v in box["size"])
        qw, qx, qy, qz = (float(v) for v in box["rotation"])
        vel = box.get("velocity") or (np.nan, np.nan)
        vx, vy = float(vel[0]), float(vel[1])
    except (KeyError, TypeError, ValueError) as exc:
        raise FdInputError(f"{where}: bad box ({exc!r})") from exc
    norm = float(np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz))
    if not (np.isfinite(norm) and norm > 1e-6):
        if problems is not None:
            problems.add("a rotation quaternion of zero or non-finite norm", where)
        yaw = np.nan
    else:
        yaw = float(yaw_from_quaternion(qw, qx, qy, qz))
    return x, y, z, w, l, h, yaw, vx, vy


def read_nuscenes_json(path: Path, method: str) -> tuple[pa.Table, dict]:
    """nuScenes detection submission → (`detections` table, summary). Boxes of classes other
    than car / pedestrian are skipped (counted in the summary); every sample token of `results`
    is recorded as covered. Raises FdInputError for invalid boxes (module docstring)."""
    check_method_name(method)
    doc = _load(path)
    cols: dict[str, list] = {f.name: [] for f in DETECTIONS}
    skipped: dict[str, int] = {}
    problems = _Problems()
    for token, boxes in doc["results"].items():
        if not isinstance(boxes, list):
            raise FdInputError(f"{path}: results[{token}] is not a list")
        for i, box in enumerate(boxes):
            where = f"{path}: results[{token}][{i}]"
            name = _box(box, where).get("detection_name")
            if name not in _CLASSES:
                skipped[str(name)] = skipped.get(str(name), 0) + 1
                continue
            vals = _box_fields(box, where, problems)
            if "detection_score" not in box:
                problems.add("no detection_score", where)
            cols["method"].append(method)
            cols["sample_token"].append(token)
            cols["detection_id"].append(i)
            cols["class"].append(name)
            for key, v in zip(("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad", "vx_mps",
                               "vy_mps"), vals):
                cols[key].append(None if key.startswith("v") and np.isnan(v) else v)
            cols["score"].append(_score(box.get("detection_score", np.nan), where))
    problems.raise_any()
    table = validate(pa.Table.from_pydict(cols, schema=DETECTIONS), DETECTIONS, str(path))
    table = with_covered_samples(table, doc["results"])
    return table, {"samples": len(doc["results"]), "boxes": table.num_rows,
                   "skipped_classes": skipped}


def _score(v, where: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        raise FdInputError(f"{where}: bad score {v!r}") from None


def read_futuredet_json(path: Path, method: str) -> tuple[pa.Table, dict]:
    """FutureDet forecast results → (`predictions` table, summary).

    Each box is one hypothesis; boxes with the same `forecast_id` in a sample form one
    detection (without forecast_id every box is its own detection). Hypotheses are numbered
    by forecast_score, highest first. Steps come from `forecast_boxes` (all must have the same
    length, at most 7). Every sample token of `results` is recorded as covered. Raises
    FdInputError for invalid boxes (module docstring).
    """
    check_method_name(method)
    doc = _load(path)
    cols: dict[str, list] = {f.name: [] for f in PREDICTIONS}
    skipped: dict[str, int] = {}
    problems = _Problems()
    n_steps = None
    for token, boxes in doc["results"].items():
        if not isinstance(boxes, list):
            raise FdInputError(f"{path}: results[{token}] is not a list")
        groups: dict = {}
        for i, box in enumerate(boxes):
            name = _box(box, f"{path}: results[{token}][{i}]").get("detection_name")
            if name not in _CLASSES:
                skipped[str(name)] = skipped.get(str(name), 0) + 1
                continue
            gid = box.get("forecast_id", f"#{i}")
            groups.setdefault(gid, []).append(i)
        for det_id, (gid, members) in enumerate(groups.items()):
            fs = [_score(boxes[i].get("forecast_score", boxes[i].get("detection_score", 0.0)),
                         f"{path}: results[{token}][{i}]") for i in members]
            ranked = [m for _, m in sorted(zip((-f for f in fs), members))]
            for hyp, i in enumerate(ranked):
                box = boxes[i]
                where = f"{path}: results[{token}][{i}]"
                if "detection_score" not in box:
                    problems.add("no detection_score", where)
                steps = box.get("forecast_boxes") or [box]
                if not isinstance(steps, list):
                    raise FdInputError(f"{where}.forecast_boxes is not a list")
                if n_steps is None:
                    n_steps = len(steps)
                    if n_steps > NUM_STEPS:
                        raise FdInputError(f"{where}: {n_steps} forecast_boxes, at most "
                                           f"{NUM_STEPS} supported")
                if len(steps) != n_steps:
                    raise FdInputError(f"{where}: {len(steps)} forecast_boxes, expected "
                                       f"{n_steps} like the first box")
                for k, sb in enumerate(steps):
                    vals = _box_fields(_box(sb, f"{where}.forecast_boxes[{k}]"),
                                       f"{where}.forecast_boxes[{k}]", problems)
                    cols["method"].append(method)
                    cols["sample_token"].append(token)
                    cols["detection_id"].append(det_id)
                    cols["hypothesis"].append(hyp)
                    cols["step"].append(k)
                    cols["class"].append(box["detection_name"])
                    for key, v in zip(("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad",
                                       "vx_mps", "vy_mps"), vals):
                        cols[key].append(None if key.startswith("v") and np.isnan(v) else v)
                    cols["detection_score"].append(
                        _score(box.get("detection_score", np.nan), where))
                    cols["forecast_score"].append(_score(
                        box.get("forecast_score", box.get("detection_score", np.nan)), where))
    problems.raise_any()
    table = validate(pa.Table.from_pydict(cols, schema=PREDICTIONS), PREDICTIONS, str(path))
    table = with_covered_samples(table, doc["results"])
    return table, {"samples": len(doc["results"]), "rows": table.num_rows,
                   "steps": n_steps or 0, "skipped_classes": skipped}


def submission_kind(format: Format) -> str:
    """The table an imported `format` becomes: detections (nuscenes-json) or predictions."""
    if format is Format.NUSCENES_TRACKING:
        raise FdInputError("--format nuscenes-tracking is an export format; import takes "
                           "nuscenes-json or futuredet-json")
    return "detections" if format is Format.NUSCENES_JSON else "predictions"


def import_submission(file: Path, format: Format, method: str, workspace: Path,
                      out: Path | None = None,
                      provenance: Provenance | None = None) -> tuple[Path, pa.Table, dict]:
    """`fd import`: read a submission JSON (nuscenes-json → detections, futuredet-json →
    predictions) whose sample tokens W knows; write W/<kind>/<method>.parquet (or `out`) and its
    record <out stem>.json beside it; record the methods rows (producer `import`, the JSON file as
    source). Returns (path, table, the reader's summary)."""
    check_method_name(method)
    kind = submission_kind(format)
    reader = read_nuscenes_json if kind == "detections" else read_futuredet_json
    table, summary = reader(file, method)
    ws = Workspace(Path(workspace))
    if not ws.table_path("samples").exists():
        raise FdInputError(f"workspace {workspace} has no samples table; run `fd prepare` first")
    known = set(ws.read("samples").column("sample_token").to_pylist())
    tokens = set(table.column("sample_token").to_pylist()) | set(listed_sample_tokens(table))
    bad = sorted(tokens - known)
    if bad:
        raise FdInputError(f"{len(bad)} sample token(s) not in workspace {workspace}, e.g. "
                           f"{', '.join(bad[:3])}")
    record = (provenance or Provenance()).recorder(ws.root)
    path = Path(out) if out is not None else ws.root / kind / f"{method}.parquet"
    config = {"format": format.value, "file": str(file), "method": method}
    write_parquet_atomic(table, path)
    write_json_atomic({"command": "import", "workspace": str(ws.root), "config": config},
                      path.with_suffix(".json"))
    record(table.column("method").unique().to_pylist() or [method], producer="import",
           kind=kind, output=path, config=config, source=file)
    return path, table, summary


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
    "import_submission",
    "submission_kind",
    "read_futuredet_json",
    "read_nuscenes_json",
    "to_nuscenes_json",
    "write_nuscenes_json",
    "yaw_to_quaternion",
]
