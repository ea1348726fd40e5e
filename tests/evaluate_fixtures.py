"""Hand-built workspace tables for the evaluator tests (no files, no devkit)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.schemas import GT_BOXES, GT_TRACKS, PREDICTIONS

STEP_US = 500_000


@dataclass
class Obj:
    """One ground-truth object at one keyframe: its trajectory from that keyframe on."""

    sample: int
    instance: str
    xy: np.ndarray  # (steps, 2) centres at t, t+1, …
    cls: str = "car"
    size: tuple = (2.0, 4.0)  # w, l
    yaw: float = 0.0
    v: tuple | None = None  # step-0 velocity; None → from the first two steps
    points: int = 10
    annotations_after: int | None = None  # default: steps − 1


def samples_table(n: int, split: str = "val", ego=(0.0, 0.0), scenes: int = 1) -> pa.Table:
    per = -(-n // scenes)
    tok = [f"s{i:04d}" for i in range(n)]
    scene = [i // per for i in range(n)]
    nxt = [tok[i + 1] if i + 1 < n and scene[i + 1] == scene[i] else "" for i in range(n)]
    return pa.table({
        "sample_token": tok, "scene_token": [f"scene{s}" for s in scene],
        "split": [split] * n, "timestamp_us": pa.array([i * STEP_US for i in range(n)], pa.int64()),
        "next_token": nxt,
        "ego_x_m": [float(ego[0])] * n, "ego_y_m": [float(ego[1])] * n,
    })


def gt_tables(objs: list[Obj]) -> tuple[pa.Table, pa.Table]:
    tr: dict[str, list] = {f.name: [] for f in GT_TRACKS}
    bx: dict[str, list] = {f.name: [] for f in GT_BOXES}
    for o in objs:
        xy = np.asarray(o.xy, float).reshape(-1, 2)
        steps = xy.shape[0]
        st = f"s{o.sample:04d}"
        tr["sample_token"].append(st)
        tr["instance_token"].append(o.instance)
        tr["annotation_token"].append(f"a-{o.instance}-{o.sample}")
        tr["category"].append("vehicle.car" if o.cls == "car" else "human.pedestrian.adult")
        tr["class"].append(o.cls)
        tr["num_lidar_pts"].append(o.points)
        tr["num_radar_pts"].append(0)
        tr["visibility"].append(4)
        tr["ego_dist_m"].append(float(np.hypot(*xy[0])))
        tr["steps_available"].append(min(steps, 7))
        tr["annotations_after"].append(steps - 1 if o.annotations_after is None
                                       else o.annotations_after)
        tr["complete"].append(steps >= 7)
        tr["subclass"].append(None)  # computed by the evaluator from the boxes
        v = o.v if o.v is not None else ((xy[1] - xy[0]) / 0.5 if steps > 1 else (0.0, 0.0))
        for k in range(min(steps, 7)):
            bx["sample_token"].append(st)
            bx["instance_token"].append(o.instance)
            bx["step"].append(k)
            bx["annotation_token"].append(f"a-{o.instance}-{o.sample + k}")
            bx["timestamp_us"].append((o.sample + k) * STEP_US)
            bx["x_m"].append(float(xy[k, 0]))
            bx["y_m"].append(float(xy[k, 1]))
            bx["z_m"].append(0.0)
            bx["w_m"].append(o.size[0])
            bx["l_m"].append(o.size[1])
            bx["h_m"].append(1.5)
            bx["yaw_rad"].append(o.yaw)
            bx["vx_mps"].append(float(v[0]) if k == 0 else None)
            bx["vy_mps"].append(float(v[1]) if k == 0 else None)
    return (pa.Table.from_pydict(tr, schema=GT_TRACKS), pa.Table.from_pydict(bx, schema=GT_BOXES))


@dataclass
class Pred:
    """One predicted trajectory (one hypothesis of one detection)."""

    sample: int
    det: int
    xy: np.ndarray  # (steps, 2)
    score: float
    cls: str = "car"
    hyp: int = 0
    fscore: float | None = None
    method: str = "m"
    size: tuple = (2.0, 4.0)
    yaw: float = 0.0
    v: tuple | None = None


def predictions_table(preds: list[Pred]) -> pa.Table:
    cols: dict[str, list] = {f.name: [] for f in PREDICTIONS}
    for p in preds:
        xy = np.asarray(p.xy, float).reshape(-1, 2)
        v = p.v if p.v is not None else ((xy[1] - xy[0]) / 0.5 if xy.shape[0] > 1 else (0, 0))
        for k in range(xy.shape[0]):
            cols["method"].append(p.method)
            cols["sample_token"].append(f"s{p.sample:04d}")
            cols["detection_id"].append(p.det)
            cols["hypothesis"].append(p.hyp)
            cols["step"].append(k)
            cols["class"].append(p.cls)
            cols["x_m"].append(float(xy[k, 0]))
            cols["y_m"].append(float(xy[k, 1]))
            cols["z_m"].append(0.0)
            cols["w_m"].append(p.size[0])
            cols["l_m"].append(p.size[1])
            cols["h_m"].append(1.5)
            cols["yaw_rad"].append(p.yaw)
            cols["vx_mps"].append(float(v[0]))
            cols["vy_mps"].append(float(v[1]))
            cols["detection_score"].append(p.score)
            cols["forecast_score"].append(p.score if p.fscore is None else p.fscore)
    return pa.Table.from_pydict(cols, schema=PREDICTIONS)


def line(x0: float, y0: float, vx: float = 0.0, vy: float = 0.0, steps: int = 7) -> np.ndarray:
    """Constant-velocity centres at 2 Hz: (steps, 2)."""
    t = np.arange(steps) * 0.5
    return np.stack([x0 + vx * t, y0 + vy * t], -1)


def as_prediction(o: Obj, det: int, score: float, **kw) -> Pred:
    """A prediction on object `o`'s own trajectory (a copy: tests may edit it)."""
    return Pred(o.sample, det, np.array(o.xy, float), score, cls=o.cls, size=o.size,
                yaw=o.yaw, v=o.v, **kw)
