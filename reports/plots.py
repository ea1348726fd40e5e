"""Plots (PNG, matplotlib Agg): forecasting precision–recall curves and bird's-eye views.

- `plot_pr`: precision–recall of AP_f per subclass (all / static / linear / non-linear), one
  line per method, from the `matches` table (ranked by detection score, ignored matches left
  out, a row's subclass is its GT's when tp_det else its own predicted one — as the evaluator)
  and the positives per subclass recorded in evaluate.json. Each curve is the precision AP
  integrates (docs/metric.md "Average precision"): precision after each operating point (equal
  scores form one), linearly interpolated at 101 recall points, 0 beyond the last recall — not
  a max-precision envelope; AP_f at a threshold pair = mean of max(p − 0.1, 0) over the points
  above recall 0.1, / 0.9. With no `threshold_m` the curve is the mean of the pairs' curves.
- `plot_bev`: one sample: LiDAR points of the keyframe (global frame), ground-truth trajectories
  green, each detection's top forecast blue and its other hypotheses cyan.
"""

from __future__ import annotations

import enum
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import FdInputError
from pipeline.geometry import bev_corners
from pipeline.io import read_table, write_bytes_atomic
from pipeline.schemas import mat44
from reports.query import connect, execute
from reports.render import DAGGER, eval_tables, is_simulated, simulated_detectors

SUBCLASS_PANELS = ("all", "static", "linear", "nonlinear")
RECALLS = np.linspace(0.0, 1.0, 101)

_PR_SQL = """
SELECT method, threshold_m, detection_score, tp_f,
       CASE WHEN tp_det THEN gt_subclass ELSE pred_subclass END AS label
FROM matches
WHERE "class" = $class AND k = $k AND NOT ignored
ORDER BY method, threshold_m, detection_score DESC, sample_token, detection_id
"""


class PlotKind(str, enum.Enum):
    PR = "pr"
    BEV = "bev"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return write_bytes_atomic(buf.getvalue(), Path(out))


def _positives(eval_json: Path, cls: str) -> dict[str, int]:
    if not eval_json.is_file():
        raise FdInputError(f"{eval_json} not found: the PR plot needs the evaluator's record of "
                           "ground-truth positives (run `fd evaluate --out ...`)")
    summary = json.loads(eval_json.read_text()).get("summary", {})
    pos = summary.get("ground_truth", {}).get(cls, {}).get("positives")
    if not pos:
        raise FdInputError(f"{eval_json} has no ground-truth positives for class {cls!r}")
    return {str(k): int(v) for k, v in pos.items()}


def interpolated_precision(ctp: np.ndarray, n: np.ndarray, npos: int,
                           score: np.ndarray | None = None) -> np.ndarray:
    """Cumulative TP counts and ranks (n,) in descending score order (and the scores, whose
    equal runs form one operating point) → (101,) precision at RECALLS as AP integrates it:
    `np.interp` over the operating points, 0 beyond the last recall; all 0 without a TP
    (pipeline.evaluate.metrics.average_precision, the same rule)."""
    if npos <= 0 or ctp.size == 0 or ctp[-1] == 0:
        return np.zeros(RECALLS.size)
    last = np.ones(ctp.size, bool) if score is None else np.r_[score[1:] != score[:-1], True]
    rec = ctp[last] / float(npos)
    prec = ctp[last] / n[last]
    return np.interp(RECALLS, rec, prec, right=0)


def pr_curve(data: dict[str, np.ndarray], method: str, threshold_m: float, sub: str,
             npos: int) -> np.ndarray:
    """(101,) `interpolated_precision` of one method, threshold and subclass panel ("all" or a
    subclass) from the `_PR_SQL` rows `data` (columns as arrays, in descending score order)."""
    sel = (data["method"] == method) & np.isclose(data["threshold_m"], threshold_m)
    if sub != "all":
        sel &= data["label"] == sub
    tp = data["tp_f"][sel].astype(bool)
    ctp = np.cumsum(tp, dtype=np.float64)
    n = np.arange(1, tp.size + 1, dtype=np.float64)
    return interpolated_precision(ctp, n, npos, data["detection_score"][sel].astype(np.float64))


def plot_pr(*, eval_dir: Path | None = None, workspace: Path | None = None, cls: str = "car",
            k: int = 1, methods: list[str] | None = None, threshold_m: float | None = None,
            out: Path | None = None) -> Path:
    """PR curves of AP_f per subclass and method → PNG (default <eval>/pr_<cls>_k<k>.png)."""
    tables = eval_tables(eval_dir, workspace)
    if "matches" not in tables:
        raise FdInputError("no matches table found; run `fd evaluate` first")
    edir = Path(eval_dir) if eval_dir is not None else Path(workspace) / "eval"
    if edir.is_file():
        edir = edir.parent
    npos = _positives(edir / "evaluate.json", cls)
    sims = simulated_detectors(Path(workspace) if workspace is not None else edir.parent)
    con = connect({"matches": tables["matches"]})
    try:
        rows = execute(con, _PR_SQL, {"class": cls, "k": k})
    finally:
        con.close()
    if rows.num_rows == 0:
        raise FdInputError(f"no matches for class {cls!r}, k={k}")
    all_methods = sorted(set(rows.column("method").to_pylist()))
    methods = methods or all_methods
    unknown = [m for m in methods if m not in all_methods]
    if unknown:
        raise FdInputError(f"unknown method(s) {', '.join(unknown)}; have {', '.join(all_methods)}")
    thresholds = sorted(set(rows.column("threshold_m").to_pylist()))
    if threshold_m is not None and not any(np.isclose(threshold_m, t) for t in thresholds):
        raise FdInputError(f"threshold {threshold_m} m not evaluated; have {thresholds}")
    data = {c: rows.column(c).to_numpy(zero_copy_only=False) for c in
            ("method", "threshold_m", "label", "detection_score", "tp_f")}

    names = {m: m + (DAGGER if is_simulated(m, sims) else "") for m in methods}
    what = "mean over thresholds" if threshold_m is None else f"threshold {threshold_m} m"
    sim_note = f"; {DAGGER} simulated detections" if any(is_simulated(m, sims)
                                                         for m in methods) else ""
    curves = {(m, sub): np.mean([pr_curve(data, m, t, sub, npos.get(sub, 0)) for t in
                                 (thresholds if threshold_m is None else [threshold_m])], axis=0)
              for m in methods for sub in SUBCLASS_PANELS}
    fig = pr_figure(curves, [names[m] for m in methods], npos,
                    f"Forecasting precision–recall, {cls}, K={k} ({what}{sim_note})")
    return _save(fig, out or edir / f"pr_{cls}_k{k}.png")


def method_styles(n: int) -> list[tuple[str, str]]:
    """(colour, line style) of n methods, all distinct: the 10 tab10 colours, then again
    dashed, dotted, dash-dotted (matplotlib's default cycle repeats colours past 10)."""
    dashes = ("-", "--", ":", "-.")
    return [(f"C{i % 10}", dashes[(i // 10) % len(dashes)]) for i in range(n)]


def pr_figure(curves: dict[tuple[int | str, str], np.ndarray], labels: list[str],
              npos: dict[str, int], title: str):
    """The PR figure: a panel per subclass, a curve per method (`curves[(method, panel)]`,
    methods in `labels` order), the legend in its own column right of the panels, clear of
    the axes and their labels."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2), sharey=True)
    methods = list(dict.fromkeys(m for m, _ in curves))
    styles = method_styles(len(methods))
    for ax, sub in zip(axes, SUBCLASS_PANELS):
        for (color, ls), method, label in zip(styles, methods, labels):
            ax.plot(RECALLS, curves[(method, sub)], color=color, ls=ls, label=label)
        ax.axhline(0.1, color="0.7", lw=0.8, ls=":")
        ax.axvline(0.1, color="0.7", lw=0.8, ls=":")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{sub} ({npos.get(sub, 0)} GT)")
        ax.set_xlabel("recall")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("precision (AP_f)")
    handles, names = axes[0].get_legend_handles_labels()
    if handles:
        fig.tight_layout(rect=(0, 0, 1, 0.93))
        fig.legend(handles, names, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=9,
                   ncol=1 + len(handles) // 16, frameon=False)
    fig.suptitle(title)
    return fig


def _dataroot(workspace: Path) -> Path | None:
    p = Path(workspace) / "prepare.json"
    if not p.is_file():
        return None
    cfg = json.loads(p.read_text())
    root = cfg.get("dataroot") or cfg.get("config", {}).get("dataroot")
    return Path(root) if root else None


def _load_points(workspace: Path, sample_row: dict) -> np.ndarray | None:
    """(N, 2) global BEV points of the keyframe, or None when the file is absent."""
    root = _dataroot(workspace)
    if root is None:
        return None
    path = root / sample_row["lidar_path"]
    if not path.is_file():
        return None
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
    m = mat44([sample_row["lidar_to_global"]])[0]
    g = pts @ m[:3, :3].T + m[:3, 3]
    return g[:, :2]


def _boxes_lines(tab: pa.Table) -> np.ndarray:
    """Step-0 rows → (N, 5, 2) closed BEV box outlines."""
    c = bev_corners(*(tab.column(n).to_numpy() for n in ("x_m", "y_m", "w_m", "l_m", "yaw_rad")))
    return np.concatenate([c, c[:, :1]], axis=1)


def _trajectories(tab: pa.Table, keys: list[str]) -> list[np.ndarray]:
    """Long-form rows (one per step) → list of (steps, 2) xy polylines, grouped by `keys`."""
    if tab.num_rows == 0:
        return []
    tab = tab.sort_by([(k, "ascending") for k in keys] + [("step", "ascending")])
    xy = np.stack([tab.column("x_m").to_numpy(), tab.column("y_m").to_numpy()], axis=1)
    key = np.asarray(["/".join(map(str, r)) for r in zip(*(tab.column(k).to_pylist()
                                                            for k in keys))])
    cut = np.flatnonzero(key[1:] != key[:-1]) + 1
    return np.split(xy, cut)


def bev_forecasts(preds: pa.Table, method: str, min_score: float) -> tuple[pa.Table, pa.Table]:
    """Predictions rows (every method, one sample) → (top, other) rows of `method`'s
    detections scoring ≥ `min_score`: a detection's top hypothesis is its highest
    `forecast_score` (ties: the lowest `hypothesis`), all its steps. Either may be empty
    (a learned model's short run rarely scores ≥ 0.3)."""
    p = preds.filter(pc.and_(pc.equal(preds.column("method"), method),
                             pc.greater_equal(preds.column("detection_score"), min_score)))
    h0 = p.filter(pc.equal(p.column("step"), 0)).sort_by(
        [("detection_id", "ascending"), ("forecast_score", "descending"),
         ("hypothesis", "ascending")])
    det = h0.column("detection_id").to_numpy()
    first = np.r_[True, det[1:] != det[:-1]] if det.size else np.zeros(0, bool)
    top_det, top_hyp = det[first], h0.column("hypothesis").to_numpy()[first]
    pd_, ph = p.column("detection_id").to_numpy(), p.column("hypothesis").to_numpy()
    at = np.minimum(np.searchsorted(top_det, pd_), max(top_det.size - 1, 0))
    is_top = (top_det[at] == pd_) & (top_hyp[at] == ph) if top_det.size else \
        np.zeros(p.num_rows, bool)
    return p.filter(pa.array(is_top)), p.filter(pa.array(~is_top))


def plot_bev(workspace: Path, sample: str, *, methods: list[str] | None = None,
             min_score: float = 0.3, range_m: float = 50.0, out: Path | None = None) -> Path:
    """Bird's-eye view of `sample` → PNG (default W/plots/bev_<sample>.png): points grey,
    GT trajectories green, top forecast blue, other hypotheses cyan (detection score ≥
    `min_score`); one panel per method (default: every method with predictions there)."""
    from matplotlib.collections import LineCollection

    ws = Path(workspace)
    sims = simulated_detectors(ws)
    samples = read_table(ws / "samples", "samples")
    srow = samples.filter(pc.equal(samples.column("sample_token"), sample))
    if srow.num_rows == 0:
        raise FdInputError(f"sample {sample!r} not in {ws / 'samples'}")
    srow = srow.to_pylist()[0]
    ego = np.array([srow["ego_x_m"], srow["ego_y_m"]])
    points = _load_points(ws, srow)

    tracks = read_table(ws / "gt_tracks", "gt_tracks")
    tracks = tracks.filter(pc.and_(pc.equal(tracks.column("sample_token"), sample),
                                   pc.is_valid(tracks.column("class"))))
    boxes = read_table(ws / "gt_boxes", "gt_boxes")
    boxes = boxes.filter(pc.and_(pc.equal(boxes.column("sample_token"), sample),
                                 pc.is_in(boxes.column("instance_token"),
                                          tracks.column("instance_token").combine_chunks())))
    gt_traj = _trajectories(boxes, ["instance_token"])
    gt_box = _boxes_lines(boxes.filter(pc.equal(boxes.column("step"), 0)))

    preds = None
    if (ws / "predictions").exists():
        preds = read_table(ws / "predictions", "predictions")
        preds = preds.filter(pc.equal(preds.column("sample_token"), sample))
    have = sorted(set(preds.column("method").to_pylist())) if preds is not None else []
    methods = methods or have or [None]
    unknown = [m for m in methods if m is not None and m not in have]
    if unknown:
        raise FdInputError(f"no predictions of {', '.join(unknown)} for sample {sample}; "
                           f"have {', '.join(have) or 'none'}")

    plt = _plt()
    fig, axes = plt.subplots(1, len(methods), figsize=(7 * len(methods), 7), squeeze=False)
    for ax, method in zip(axes[0], methods):
        if points is not None:
            near = np.all(np.abs(points - ego) < range_m, axis=1)
            ax.scatter(points[near, 0], points[near, 1], s=0.2, c="0.55", linewidths=0)
        ax.add_collection(LineCollection(gt_box, colors="green", linewidths=1.0))
        ax.add_collection(LineCollection(gt_traj, colors="green", linewidths=1.6,
                                         label="ground truth"))
        drawn = ""
        if method is not None:
            tops, others = bev_forecasts(preds, method, min_score)
            ax.add_collection(LineCollection(
                _trajectories(others, ["detection_id", "hypothesis"]), colors="cyan",
                linewidths=1.0, label="other hypotheses"))
            ax.add_collection(LineCollection(
                _trajectories(tops, ["detection_id", "hypothesis"]), colors="blue",
                linewidths=1.4, label="top forecast"))
            ax.add_collection(LineCollection(
                _boxes_lines(tops.filter(pc.equal(tops.column("step"), 0))),
                colors="blue", linewidths=0.8))
            n_all = len(np.unique(preds.filter(pc.equal(preds.column("method"), method))
                                  .column("detection_id").to_numpy()))
            n_top = len(np.unique(tops.column("detection_id").to_numpy()))
            drawn = f", {n_top} of {n_all} detections"
        ax.plot(*ego, marker="^", color="red", ms=8, ls="", label="ego")
        ax.set_xlim(ego[0] - range_m, ego[0] + range_m)
        ax.set_ylim(ego[1] - range_m, ego[1] + range_m)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, global)")
        ax.set_ylabel("y (m, global)")
        note = "" if points is not None else " — LiDAR file not found"
        if method is not None and is_simulated(method, sims):
            note += " — simulated detections"
        ax.set_title(f"{method or 'ground truth only'} (score ≥ {min_score}{drawn}){note}",
                     fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(f"sample {sample} ({srow['scene_name']}, frame {srow['frame_idx']})")
    return _save(fig, out or ws / "plots" / f"bev_{sample}.png")
