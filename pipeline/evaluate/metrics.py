"""Metrics from matches: nuScenes AP, displacement errors at and averaged over recall, and
the metrics rows of a class (docs/metric.md "Average precision", "Displacement errors",
"Subclasses")."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.evaluate.config import ALL, MEAN, EvalConfig
from pipeline.evaluate.matches import MatchPart
from pipeline.evaluate.predictions import Hypotheses
from pipeline.schemas import SUBCLASSES


def average_precision(tp: np.ndarray, score: np.ndarray, npos: int, min_recall: float = 0.1,
                      min_precision: float = 0.1, n_points: int = 101) -> float:
    """nuScenes AP of predictions sorted by descending score (tp (n,) bool, score (n,))."""
    if npos == 0 or tp.size == 0:
        return 0.0
    ctp = np.cumsum(tp, dtype=np.float64)
    if ctp[-1] == 0:
        return 0.0
    cfp = np.arange(1, tp.size + 1, dtype=np.float64) - ctp
    last = np.r_[score[1:] != score[:-1], True]  # end of each group of equal scores
    prec = ctp[last] / (cfp[last] + ctp[last])
    rec = ctp[last] / float(npos)
    p = np.interp(np.linspace(0, 1, n_points), rec, prec, right=0)
    p = p[round((n_points - 1) * min_recall) + 1:] - min_precision
    p[p < 0] = 0
    return float(np.mean(p)) / (1.0 - min_precision)


def displacement_at_recall(err: np.ndarray, npos: int, recall: float) -> float:
    """Mean of `err` (errors of the TPs in score order) over the shortest prefix reaching
    `recall` of `npos` positives; NaN when the recall is not reached."""
    m = math.ceil(recall * npos - 1e-9)
    if npos == 0 or m > err.size or m <= 0:
        return math.nan
    return float(np.mean(err[:m]))


def displacement_avg_recall(err: np.ndarray, npos: int, min_recall: float = 0.1,
                            n_points: int = 101) -> float:
    """Mean over recall points r > min_recall (of n_points in [0, 1]) that are reached of the
    mean error of the TPs up to recall r (SPF2-style average over recall)."""
    if npos == 0 or err.size == 0:
        return math.nan
    r = np.linspace(0, 1, n_points)[round((n_points - 1) * min_recall) + 1:]
    m = np.ceil(r * npos - 1e-9).astype(np.int64)
    m = m[(m >= 1) & (m <= err.size)]
    if m.size == 0:
        return math.nan
    cm = np.cumsum(err) / np.arange(1, err.size + 1)
    return float(np.mean(cm[m - 1]))


@dataclass(frozen=True)
class Ranked:
    """The n evaluated predictions of one method, class, K and threshold pair, by descending
    detection score (ignored ones left out)."""

    score: np.ndarray  # (n,)
    tp_det: np.ndarray  # (n,) bool
    tp_f: np.ndarray  # (n,) bool
    label: np.ndarray  # (n,) int8 subclass code each counts in (MatchPart.label)
    ade: np.ndarray  # (n,) m, NaN unless tp_det
    fde: np.ndarray  # (n,) m, NaN unless tp_det

    def subset(self, sel: np.ndarray | slice) -> Ranked:
        return Ranked(self.score[sel], self.tp_det[sel], self.tp_f[sel], self.label[sel],
                      self.ade[sel], self.fde[sel])


def class_rows(parts: Sequence[MatchPart], hyps: Hypotheses, cls: str, npos: dict,
               config: EvalConfig) -> list[dict]:
    """The METRICS rows of class `cls` from its parts (in K, threshold order): per part,
    method and subclass, then the threshold averages and the `mean` subclass.

    npos: positives per subclass (`all`, static, …). Ignored predictions leave the score
    sequence; all methods share one stable score order, then are taken apart.
    """
    rows: list[dict] = []
    det = by_score = None
    for p in parts:
        if p.det is not det:  # the parts of a class share their detections
            det, by_score = p.det, np.argsort(-hyps.score[p.det], kind="stable")
        o = by_score[~p.ignored[by_score]]
        ranked = Ranked(hyps.score[det], p.tp_det, p.tp_f, p.label, p.ade, p.fde)
        method = hyps.method[det]
        for mi, name in enumerate(hyps.methods):
            sel = o[method[o] == mi] if len(hyps.methods) > 1 else o
            key = {"method": name, "class": cls, "k": p.k}
            rows += _part_rows(ranked.subset(sel), key, p.threshold_m, p.final_threshold_m,
                               npos, config)
    rows += _averages(rows, cls, config)
    return rows


def _part_rows(r: Ranked, key: dict, dthr: float, fthr: float, npos: dict,
               config: EvalConfig) -> list[dict]:
    """Metric rows of one (method, class, K, threshold pair) for `all` and each subclass."""
    h = config.horizon_steps
    rows = []
    for sc in (ALL,) + (SUBCLASSES if h > 0 else ()):
        sel = slice(None) if sc == ALL else (r.label == SUBCLASSES.index(sc))
        sc_score, sc_tp, sc_tpf = r.score[sel], r.tp_det[sel], r.tp_f[sel]
        n = npos[sc]
        base = dict(key, subclass=sc)
        ap = average_precision(sc_tp, sc_score, n, config.min_recall, config.min_precision,
                               config.recall_points)
        rows.append(dict(base, metric="AP_det", threshold_m=dthr, final_threshold_m=None,
                         value=ap))
        if h == 0:
            continue
        apf = average_precision(sc_tpf, sc_score, n, config.min_recall, config.min_precision,
                                config.recall_points)
        rows.append(dict(base, metric="AP_f", threshold_m=dthr, final_threshold_m=fthr,
                         value=apf))
        a, f = r.ade[sel][sc_tp], r.fde[sel][sc_tp]
        vals = {
            "ADE": displacement_avg_recall(a, n, config.min_recall, config.recall_points),
            "FDE": displacement_avg_recall(f, n, config.min_recall, config.recall_points),
            "MR": float(np.mean(f > config.miss_threshold_m)) if f.size else math.nan,
        }
        for rec in config.displacement_recalls:
            pct = round(rec * 100)
            vals[f"ADE@{pct}"] = displacement_at_recall(a, n, rec)
            vals[f"FDE@{pct}"] = displacement_at_recall(f, n, rec)
        for metric, v in vals.items():
            rows.append(dict(base, metric=metric, threshold_m=dthr, final_threshold_m=None,
                             value=None if math.isnan(v) else v))
    return rows


def _averages(rows: list[dict], cls: str, config: EvalConfig) -> list[dict]:
    """The threshold-averaged rows of class `cls`, then its `mean` subclass rows (of every
    threshold and of the averages)."""
    groups: dict[tuple, list] = {}
    for r in rows:
        if r["class"] == cls and r["threshold_m"] is not None:
            groups.setdefault((r["method"], r["subclass"], r["metric"], r["k"]), []).append(
                r["value"])
    avg = []
    for (method, sc, metric, k), vals in groups.items():
        v = None if any(x is None for x in vals) else float(np.mean(vals))
        avg.append(dict(method=method, **{"class": cls}, subclass=sc, metric=metric, k=k,
                        threshold_m=None, final_threshold_m=None, value=v))
    if config.horizon_steps == 0:
        return avg
    groups = {}
    for r in rows + avg:
        if r["class"] == cls and r["subclass"] in SUBCLASSES:
            groups.setdefault((r["method"], r["metric"], r["k"], r["threshold_m"],
                               r["final_threshold_m"]), []).append(r["value"])
    mean = []
    for (method, metric, k, th, fth), vals in groups.items():
        v = None if len(vals) != 3 or any(x is None for x in vals) else float(np.mean(vals))
        mean.append(dict(method=method, **{"class": cls}, subclass=MEAN, metric=metric, k=k,
                         threshold_m=th, final_threshold_m=fth, value=v))
    return avg + mean
