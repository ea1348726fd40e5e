"""Predicted trajectories: read, validate and group a `predictions` table by detection."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.evaluate.arrays import column_np, encode, f64, narrow_int, ranks
from pipeline.evaluate.ground_truth import Samples
from pipeline.geometry import subclass_codes
from pipeline.io import read_table
from pipeline.schemas import PREDICTION_STRING_KEYS, ObjectClass, as_predictions

_FLOAT_COLUMNS = ("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad", "detection_score",
                  "forecast_score", "vx_mps", "vy_mps")
_NULLABLE = ("vx_mps", "vy_mps")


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

    def subclass_codes(self, samples: Samples, horizon: int) -> np.ndarray:
        """(H,) int8 motion subclass code of every predicted trajectory at `horizon` steps
        (−1 if horizon = 0); the time to the horizon is the real keyframe offset of the
        detection's sample (docs/metric.md "Motion subclass")."""
        n = self.hyp_id.size
        if horizon == 0 or n == 0:
            return np.full(n, -1, np.int8)
        det_of_hyp = np.repeat(np.arange(self.count.size), self.count)
        dt = samples.horizon_dt_s(self.sample_idx[det_of_hyp], horizon)
        return subclass_codes(self.box(0), self.box(horizon), self.velocity0, dt)


def _invalid(msg: str) -> FdInputError:
    return FdInputError(f"predictions: {msg}")


def read_predictions(path: Path) -> pa.Table:
    """Read a predictions/detections Parquet file or folder, string keys dictionary-encoded
    (skips hashing millions of sample tokens)."""
    return read_table(path, "predictions", read_dictionary=PREDICTION_STRING_KEYS)


def _float_columns(t: pa.Table) -> dict[str, np.ndarray]:
    """The float columns of a `predictions` table as float64, NULL → NaN; raises where a
    column other than the velocity has NULLs, or any has NaN/inf values."""
    out = {}
    for c in _FLOAT_COLUMNS:
        col = t.column(c)
        if c not in _NULLABLE and col.null_count:
            raise _invalid(f"column {c} has NULL values")
        vals = out[c] = f64(t, c)
        finite = np.isfinite(vals)
        if finite.all():
            continue
        bad = ~finite
        if c in _NULLABLE and col.null_count:
            bad &= ~np.asarray(col.is_null().to_numpy(zero_copy_only=False), bool)
        if bad.any():
            raise _invalid(f"column {c} has {int(bad.sum())} NaN/inf value(s)")
    return out


def _sample_rows(t: pa.Table, samples: Samples) -> np.ndarray:
    """(R,) int32 index into `samples` of every row; raises for unknown tokens."""
    s_code, s_vals = encode(t.column("sample_token"))
    pos = {tok: i for i, tok in enumerate(samples.tokens)}
    s_map = np.array([pos.get(v, -1) for v in s_vals], np.int32)
    if (s_map < 0).any():
        missing = [v for v, m in zip(s_vals, s_map) if m < 0]
        raise _invalid(f"{len(missing)} unknown sample token(s), e.g. {', '.join(missing[:3])}")
    return s_map[s_code]


def _method_rows(t: pa.Table) -> tuple[np.ndarray, tuple[str, ...], np.ndarray, list]:
    """(method index into the sorted method names per row, the sorted names, the raw
    codes, the raw names)."""
    m_code, m_names = encode(t.column("method"))
    m_order = np.argsort(np.array(m_names, dtype=object))
    m_rank = np.empty(len(m_order), narrow_int(len(m_order)))
    m_rank[m_order] = np.arange(len(m_order))
    return m_rank[m_code], tuple(sorted(m_names)), m_code, m_names


def load_hypotheses(table: pa.Table, samples: Samples, horizon: int,
                    classes: Sequence[str]) -> Hypotheses:
    """Validate a `predictions` table and group it by detection. Raises FdInputError.

    Steps beyond `horizon` are dropped; classes not in `classes` are dropped.
    """
    t = as_predictions(table)
    for c in ("method", "sample_token", "class", "detection_id", "hypothesis", "step"):
        if t.column(c).null_count:
            raise _invalid(f"column {c} has NULL values")
    cols_f64 = _float_columns(t)
    known = {o.value for o in ObjectClass}
    cls_code, cls_values = encode(t.column("class"))
    unknown = sorted(set(cls_values) - known)
    if unknown:
        raise _invalid(f"unknown class(es) {', '.join(unknown)}; known: "
                       f"{', '.join(sorted(known))}")
    # per-row arrays are kept narrow (int32 / int16 / int8): each int64 array of this length
    # is ~30 MB of fresh memory for nuScenes val, slow to touch on shared VMs
    sample_idx = _sample_rows(t, samples)
    method, methods, m_code, m_names = _method_rows(t)
    det = np.asarray(column_np(t.column("detection_id")), np.int64)
    hyp = column_np(t.column("hypothesis"))  # int16
    step = column_np(t.column("step"))  # int8
    if step.size and step.min() < 0:
        raise _invalid("negative step")
    if hyp.size and hyp.min() < 0:
        raise _invalid("negative hypothesis")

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
            raise _invalid(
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
        raise _invalid(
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
        raise _invalid("a detection's hypotheses have different classes")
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
    return select_detections(hyps, keep_cls)


def select_detections(h: Hypotheses, keep: np.ndarray) -> Hypotheses:
    """Keep detections where `keep` (D,) is true, with their hypotheses."""
    if keep.all():
        return h
    d = np.flatnonzero(keep)
    counts = h.count[d]
    hyp_idx = np.repeat(h.first[d], counts) + ranks(counts)
    first = np.r_[0, np.cumsum(counts)[:-1]].astype(np.int64) if d.size else d
    return Hypotheses(methods=h.methods, method=h.method[d], sample_idx=h.sample_idx[d],
                      detection_id=h.detection_id[d], cls=h.cls[d], score=h.score[d],
                      first=first, count=counts, hyp_id=h.hyp_id[hyp_idx],
                      hyp_forecast_score=h.hyp_forecast_score[hyp_idx],
                      x=h.x[hyp_idx], y=h.y[hyp_idx], w=h.w[hyp_idx], l=h.l[hyp_idx],
                      yaw=h.yaw[hyp_idx], velocity0=h.velocity0[hyp_idx])
