"""The metrics of one class on cluster-bootstrap resamples, recomputed exactly from the matches
(docs/metric.md "Bootstrap intervals").

A resample is a weight per cluster (how often it was drawn); it is the evaluation of the data
set in which every keyframe of a cluster appears that many times. Matching is per keyframe, so
a copy's matches are the original's: the resample's AP is the weighted AP of the one sorted
prediction list of each (method, class, K, threshold pair, subclass), true and false positives
counted with their cluster's weight, positives likewise. Copies of one prediction share its
score, so they are one operating point; AP does not depend on their order.

AP needs, for each recall point r, the last operating point with recall ≤ r and the next one
(`np.interp`). Those are the end of a group (equal scores) that holds a true positive and the
point just before such a group, or the last point: only they are computed, from cumulative
weights of the true positives (short lists) and of all predictions (one cumulative sum per
method and base subclass, shared by every K and threshold), chunked over resamples. No loop
runs over predictions or ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.evaluate.config import ALL, EvalConfig
from pipeline.evaluate.matches import MatchPart
from pipeline.schemas import SUBCLASSES

CHUNK_ELEMENTS = 2 ** 24  # resamples per chunk × predictions of a method (64 MiB of int32)


def padded_cumsum(v: np.ndarray) -> np.ndarray:
    """(R, Q) → (R, Q + 1) cumulative sums along axis 1 with a leading 0 column."""
    out = np.zeros((v.shape[0], v.shape[1] + 1), np.int64 if v.dtype.kind in "ub" else v.dtype)
    np.cumsum(v, axis=1, out=out[:, 1:])
    return out


def search_rows(rows: np.ndarray, queries: np.ndarray, side: str) -> np.ndarray:
    """Row by row `np.searchsorted(rows[b], queries[b], side)` of integer arrays (R, Q) with
    nondecreasing rows and (R, J) queries, in one call: rows are shifted apart by integer
    offsets (exact)."""
    n_rows, q = rows.shape
    if q == 0:
        return np.zeros(queries.shape, np.int64)
    lo = min(int(rows[:, 0].min()), int(queries.min()))  # rows are sorted: ends suffice
    span = max(int(rows[:, -1].max()), int(queries.max())) - lo + 1
    shift = np.arange(n_rows, dtype=np.int64)[:, None] * span - lo
    flat = np.add(rows, shift, dtype=np.int64).ravel()
    found = np.searchsorted(flat, np.add(queries, shift, dtype=np.int64).ravel(), side)
    return found.reshape(queries.shape) - np.arange(n_rows, dtype=np.int64)[:, None] * q


def recall_counts(r: np.ndarray, npos: np.ndarray) -> np.ndarray:
    """(R, J) largest integer t with float(t / npos[b]) ≤ r[j] (npos > 0): the most true
    positives whose recall, computed as `average_precision` does, is still ≤ r."""
    t = np.floor(r[None, :] * npos[:, None]).astype(np.int64)
    den = npos[:, None].astype(np.float64)
    for _ in range(2):  # the product is off by at most one count
        t += ((t + 1) / den <= r[None, :])
        t -= (t / den > r[None, :])
    return t


@dataclass(frozen=True)
class Curve:
    """The operating points of one true-positive flag (det or f) of one list that AP needs:
    per TP-holding score group g, the point before it and its end; the last point apart."""

    cl: np.ndarray  # (T,) cluster of each true positive, in list order
    g_first: np.ndarray  # (G,) index into the TPs of the first TP of group g
    g_stop: np.ndarray  # (G,) index after its last TP
    cw_before: tuple[np.ndarray, np.ndarray]  # (G,) (base, correction) cumsum columns
    cw_end: tuple[np.ndarray, np.ndarray]
    cw_last: tuple[int, int]


@dataclass(frozen=True)
class ListPlan:
    """One (method, K, threshold pair, subclass) list: its curves, displacement errors and
    which base cumulative sum (−1 all, else a base subclass) plus sparse correction gives the
    cumulative weight of its predictions."""

    key: tuple  # (subclass, k, threshold_m)
    base: int
    x_cl: np.ndarray  # (X,) clusters of the positions where the list differs from its base
    x_coef: np.ndarray  # (X,) +1 in the list only, −1 in the base only
    det: Curve
    f: Curve | None
    ade: np.ndarray  # (T,) m, of the det TPs
    fde: np.ndarray  # (T,) m
    npos: np.ndarray  # (C,) counted ground truth per cluster


def _curve(tp_pos: np.ndarray, cl: np.ndarray, gstart: np.ndarray, gend: np.ndarray,
           base_pos: np.ndarray | None, x_pos: np.ndarray, n: int) -> Curve:
    """The Curve of the true positives at positions `tp_pos` (ascending) of a method's list.

    gstart / gend (n,): first / last position of each position's equal-score group;
    base_pos: positions of the base list (None: every position); x_pos: correction positions."""
    g = gstart[tp_pos]
    new = np.r_[True, g[1:] != g[:-1]] if g.size else np.zeros(0, bool)
    first = np.flatnonzero(new)
    stop = np.r_[first[1:], g.size]
    e_before = g[first] - 1
    e_end = gend[tp_pos[first]]

    def cols(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b = e + 1 if base_pos is None else np.searchsorted(base_pos, e, "right")
        return b, np.searchsorted(x_pos, e, "right")

    last = (n if base_pos is None else base_pos.size, x_pos.size)
    return Curve(cl[tp_pos], first, stop, cols(e_before), cols(e_end), last)


def method_plans(parts: Sequence[MatchPart], order: np.ndarray, base_label: np.ndarray,
                 cl: np.ndarray, score: np.ndarray, npos_cl: dict[str, np.ndarray],
                 horizon: int) -> Iterator[ListPlan]:
    """The list plans of one method: `order` (n,) indexes the parts' arrays in the method's
    score order (stable), `base_label` (n,) int8 rank-0 subclass code, `cl` (n,) clusters,
    `score` (n,) in that order; npos_cl: counted GT per cluster for `all` and each subclass."""
    n = order.size
    new = np.r_[True, score[1:] != score[:-1]] if n else np.zeros(0, bool)
    starts = np.flatnonzero(new)
    size = np.diff(np.r_[starts, n])
    gstart = np.repeat(starts, size)
    gend = np.repeat(starts + size - 1, size)
    base_pos = [np.flatnonzero(base_label == i) for i in range(len(SUBCLASSES))]
    for p in parts:
        ign, tp, tpf = p.ignored[order], p.tp_det[order], p.tp_f[order]
        label = p.label[order]
        ade, fde = p.ade[order], p.fde[order]
        for sc in (ALL,) + (SUBCLASSES if horizon > 0 else ()):
            if sc == ALL:
                base, in_list, in_base, bpos = -1, ~ign, np.ones(n, bool), None
            else:
                base = SUBCLASSES.index(sc)
                in_list, in_base, bpos = ~ign & (label == base), base_label == base, \
                    base_pos[base]
            x_pos = np.flatnonzero(in_list != in_base)
            coef = in_list[x_pos].astype(np.int32) - in_base[x_pos]
            t_pos = np.flatnonzero(in_list & tp)
            det = _curve(t_pos, cl, gstart, gend, bpos, x_pos, n)
            f = _curve(np.flatnonzero(in_list & tpf), cl, gstart, gend, bpos, x_pos, n) \
                if horizon > 0 else None
            yield ListPlan((sc, p.k, p.threshold_m), base, cl[x_pos], coef,
                           det, f, ade[t_pos], fde[t_pos], npos_cl[sc])


def _cw(base_cum: np.ndarray, corr: np.ndarray, cols: tuple[np.ndarray, np.ndarray],
        g: np.ndarray) -> np.ndarray:
    """(R, J) cumulative list weight at points `cols[.][g]` (g (R, J) group indices)."""
    return (np.take_along_axis(base_cum, cols[0][g], axis=1)
            + np.take_along_axis(corr, cols[1][g], axis=1))


def weighted_ap(c: Curve, w: np.ndarray, base_cum: np.ndarray, corr: np.ndarray,
                npos: np.ndarray, config: EvalConfig) -> tuple[np.ndarray, np.ndarray]:
    """(R,) AP of the curve under cluster weights w (R, C), and its (R, T + 1) padded TP
    cumulative weights. npos (R,) weighted positives."""
    n_res = w.shape[0]
    ctp = padded_cumsum(w[:, c.cl])
    out = np.zeros(n_res)
    npts = config.recall_points
    r = np.linspace(0, 1, npts)[round((npts - 1) * config.min_recall) + 1:]
    ok = (npos > 0) & (ctp[:, -1] > 0)  # else AP 0, as `average_precision`
    if not ok.any() or c.g_first.size == 0:
        return out, ctp
    n_b = np.where(ok, npos, 1).astype(np.float64)
    end_ctp = ctp[:, c.g_stop]  # (R, G) TPs up to each group's end
    t = recall_counts(r, n_b.astype(np.int64))
    g = search_rows(end_ctp, t, "right")  # first group whose end has recall > r
    n_g = c.g_first.size
    last = g == n_g
    gc = np.minimum(g, n_g - 1)
    ctp_b = np.take_along_axis(ctp, c.g_first[gc], axis=1).astype(np.float64)
    ctp_e = np.take_along_axis(end_ctp, gc, axis=1).astype(np.float64)
    cw_b = _cw(base_cum, corr, c.cw_before, gc).astype(np.float64)
    cw_e = _cw(base_cum, corr, c.cw_end, gc).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        rec_b, rec_e = ctp_b / n_b[:, None], ctp_e / n_b[:, None]
        prec_b, prec_e = ctp_b / cw_b, ctp_e / cw_e
        slope = (prec_e - prec_b) / (rec_e - rec_b)
        val = np.where(rec_b == r, prec_b, slope * (r - rec_b) + prec_b)
        val = np.where(cw_b == 0, prec_e, val)  # no prediction before: np.interp's left value
        # past the last TP group: the last point, where recall == r, else right = 0
        cw_l = (base_cum[:, c.cw_last[0]] + corr[:, c.cw_last[1]]).astype(np.float64)
        ctp_l = ctp[:, -1].astype(np.float64)
        at_last = np.where(ctp_l[:, None] / n_b[:, None] == r, (ctp_l / cw_l)[:, None], 0.0)
    val = np.where(last, at_last, val)
    p = np.maximum(val - config.min_precision, 0)
    out = np.where(ok, p.mean(axis=1) / (1.0 - config.min_precision), 0.0)
    return out, ctp


def weighted_displacements(errors: dict[str, np.ndarray], wt: np.ndarray, ctp: np.ndarray,
                           npos: np.ndarray, config: EvalConfig) -> dict[str, np.ndarray]:
    """name → (R,) SPF2 average over recall (`name`) and @recall means (`name@60`, …) of each
    error (T,) over the det TPs, as `displacement_avg_recall` / `displacement_at_recall` of the
    weighted TP list. wt: (R, T) TP weights; ctp: (R, T + 1) their padded cumulative sums."""
    total = ctp[:, -1]
    npts = config.recall_points
    r = np.linspace(0, 1, npts)[round((npts - 1) * config.min_recall) + 1:]
    recalls = np.r_[r, np.asarray(config.displacement_recalls, np.float64)]
    m = np.ceil(recalls[None, :] * npos[:, None] - 1e-9).astype(np.int64)  # (R, J)
    valid = (m >= 1) & (m <= total[:, None]) & (npos[:, None] > 0)
    n_t = next(iter(errors.values())).size
    if n_t:  # the TP reaching count m, and the count before it
        j = np.clip(search_rows(ctp[:, 1:], m, "left"), 0, n_t - 1)
        before = np.take_along_axis(ctp, j, axis=1)
    n_r = r.size
    cnt = valid[:, :n_r].sum(axis=1)
    out = {}
    for name, err in errors.items():
        prefix = np.full(m.shape, np.nan)
        if n_t:
            s = np.take_along_axis(padded_cumsum(wt * err), j, axis=1) + (m - before) * err[j]
            with np.errstate(invalid="ignore", divide="ignore"):
                prefix = np.where(valid, s / m, np.nan)
        with np.errstate(invalid="ignore"):
            avg = np.where(cnt > 0, np.nansum(prefix[:, :n_r], axis=1) / np.maximum(cnt, 1),
                           np.nan)
        out[name] = np.where((npos > 0) & (total > 0), avg, np.nan)
        for i, rec in enumerate(config.displacement_recalls):
            out[f"{name}@{round(rec * 100)}"] = prefix[:, n_r + i]
    return out


def plan_values(plan: ListPlan, w: np.ndarray, base_cum: np.ndarray,
                config: EvalConfig) -> dict[str, np.ndarray]:
    """metric → (R,) values of one list under weights w (R, C); base_cum: (R, n + 1) padded
    cumulative weights of the plan's base list."""
    corr = padded_cumsum(w[:, plan.x_cl] * plan.x_coef)
    npos = w @ plan.npos
    ap, ctp = weighted_ap(plan.det, w, base_cum, corr, npos, config)
    vals = {"AP_det": ap}
    if plan.f is None:
        return vals
    vals["AP_f"] = weighted_ap(plan.f, w, base_cum, corr, npos, config)[0]
    wt = w[:, plan.det.cl].astype(np.float64)
    total = ctp[:, -1]
    vals |= weighted_displacements({"ADE": plan.ade, "FDE": plan.fde}, wt, ctp, npos, config)
    miss = (wt * (plan.fde > config.miss_threshold_m)).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        vals["MR"] = np.where(total > 0, miss / total, np.nan)
    return vals


def method_resamples(parts: Sequence[MatchPart], order: np.ndarray, base_label: np.ndarray,
                     cl: np.ndarray, score: np.ndarray, npos_cl: dict[str, np.ndarray],
                     weights: np.ndarray, config: EvalConfig) -> dict[tuple, np.ndarray]:
    """(subclass, metric, k, threshold_m) → (B,) resampled values of one
    method's per-threshold rows. weights: (B, C) cluster counts."""
    plans = list(method_plans(parts, order, base_label, cl, score, npos_cl,
                              config.horizon_steps))
    n_res = weights.shape[0]
    out: dict[tuple, np.ndarray] = {}
    step = max(1, min(n_res, CHUNK_ELEMENTS // max(order.size, 1)))
    base_pos = [np.flatnonzero(base_label == i) for i in range(len(SUBCLASSES))]
    # int32 sums are exact while no resample's total weight of predictions reaches 2^31
    if (weights @ np.bincount(cl, minlength=weights.shape[1])).max(initial=0) < 2 ** 31:
        weights = weights.astype(np.int32)
    for lo in range(0, n_res, step):
        w = weights[lo:lo + step]
        cums = {-1: padded_cumsum(w[:, cl])}
        if config.horizon_steps > 0:
            for i, pos in enumerate(base_pos):
                cums[i] = padded_cumsum(w[:, cl[pos]])
        for plan in plans:
            sc, k, thr = plan.key
            for metric, v in plan_values(plan, w, cums[plan.base], config).items():
                out.setdefault((sc, metric, k, thr), np.empty(n_res))[lo:lo + step] = v
    return out


def interval(values: np.ndarray, level: float) -> tuple[float | None, float | None,
                                                         float | None]:
    """(low, high, se) of resampled values: the percentile interval at `level` and the
    standard deviation; all None when a resample leaves the metric undefined."""
    if values.size == 0 or np.isnan(values).any():
        return None, None, None
    a = (1.0 - level) / 2
    low, high = np.quantile(values, [a, 1.0 - a])
    se = float(np.std(values, ddof=1)) if values.size > 1 else math.nan
    return float(low), float(high), None if math.isnan(se) else se
