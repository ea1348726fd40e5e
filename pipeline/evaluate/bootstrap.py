"""Cluster-bootstrap intervals and paired differences of an evaluation (docs/metric.md
"Bootstrap intervals"): the clusters (whole scenes or contiguous segments of one), one set of
resample weights shared by every method and class, the intervals of the metrics rows and the
`metric_differences` table."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.evaluate.config import ALL, MEAN, BootstrapConfig, BootstrapUnit, EvalConfig
from pipeline.evaluate.ground_truth import Samples
from pipeline.evaluate.matches import MatchPart
from pipeline.evaluate.predictions import Hypotheses
from pipeline.evaluate.resample import interval, method_resamples
from pipeline.schemas import METRIC_DIFFERENCES, SUBCLASSES


class TooFewClusters(FdInputError):
    """The evaluated samples form fewer than 2 clusters of the unit: nothing to resample."""


def cluster_ids(s: Samples, in_eval: np.ndarray, cfg: BootstrapConfig) -> tuple[np.ndarray, int]:
    """((S,) cluster of each evaluated sample, −1 elsewhere; the number of clusters C).
    A segment is `segment_length` consecutive keyframes of one scene (by timestamp)."""
    if s.scene is None:
        raise FdInputError("--bootstrap needs the samples' scene_token column")
    scene_codes = np.unique(s.scene.astype(str), return_inverse=True)[1].astype(np.int64)
    key = scene_codes
    if cfg.unit is BootstrapUnit.SEGMENT:
        order = np.lexsort((s.timestamp_us, scene_codes))
        sc = scene_codes[order]
        start = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])
        frame = np.empty(sc.size, np.int64)
        frame[order] = np.arange(sc.size) - np.repeat(start, np.diff(np.r_[start, sc.size]))
        key = scene_codes * (frame.max(initial=0) + 1) + frame // cfg.segment_length
    out = np.full(s.tokens.size, -1, np.int64)
    used, out[in_eval] = np.unique(key[in_eval], return_inverse=True)
    if used.size < 2:
        raise TooFewClusters(f"--bootstrap-unit {cfg.unit.value}: the evaluated samples form "
                           f"{used.size} cluster; resampling needs at least 2")
    return out, int(used.size)


def draw_weights(n_clusters: int, cfg: BootstrapConfig) -> np.ndarray:
    """(B, C) int64: how often each cluster is drawn in each resample (C draws with
    replacement; the same seed gives the same weights)."""
    rng = np.random.default_rng(cfg.seed)
    return rng.multinomial(n_clusters, np.full(n_clusters, 1.0 / n_clusters), cfg.resamples)


class Bootstrap:
    """The resamples of one evaluation: `add_class` per class, then `intervals` for the
    metrics rows and `differences` for the paired method differences."""

    def __init__(self, cfg: BootstrapConfig, s: Samples, in_eval: np.ndarray):
        self.cfg = cfg
        self.cluster, self.n_clusters = cluster_ids(s, in_eval, cfg)
        self.weights = draw_weights(self.n_clusters, cfg)
        self.values: dict[tuple, np.ndarray] = {}  # (method, class, subclass, metric, k, thr)

    def add_class(self, parts: Sequence[MatchPart], hyps: Hypotheses, hyp_sub: np.ndarray,
                  cls: str, gt_sample: np.ndarray, gt_status: np.ndarray,
                  gt_subclass: np.ndarray, config: EvalConfig) -> None:
        """Resample every row of class `cls` from its parts (one class's K × threshold
        parts, sharing their detections) and its matchable GT (sample, status, subclass)."""
        if not parts:
            return
        det = parts[0].det
        by_score = np.argsort(-hyps.score[det], kind="stable")
        counted = gt_status == 1
        gcl = self.cluster[gt_sample]
        npos = {ALL: np.bincount(gcl[counted], minlength=self.n_clusters)}
        for i, sc in enumerate(SUBCLASSES):
            npos[sc] = np.bincount(gcl[counted & (gt_subclass == i)], minlength=self.n_clusters)
        label0 = hyp_sub[hyps.first[det]]
        cl = self.cluster[hyps.sample_idx[det]]
        method = hyps.method[det]
        for mi, name in enumerate(hyps.methods):
            order = by_score[method[by_score] == mi]
            vals = method_resamples(parts, order, label0[order], cl[order],
                                    hyps.score[det][order], npos, self.weights, config)
            vals |= _averages(vals, config.horizon_steps)
            for (sc, metric, k, thr), v in vals.items():
                self.values[(name, cls, sc, metric, k, thr)] = v

    def intervals(self, rows: list[dict]) -> list[dict]:
        """The metrics rows with ci_low, ci_high and se (None where not resampled)."""
        out = []
        for r in rows:
            v = self.values.get((r["method"], r["class"], r["subclass"], r["metric"], r["k"],
                                 r["threshold_m"]))
            ci = (None, None, None) if v is None or r["value"] is None else \
                interval(v, self.cfg.level)
            out.append(dict(r, ci_low=ci[0], ci_high=ci[1], se=ci[2]))
        return out

    def differences(self, rows: list[dict]) -> pa.Table:
        """metric_differences: for every ordered pair of methods and every threshold-averaged
        row both have, method − versus with its paired interval (the same resamples)."""
        point = {(r["method"], r["class"], r["subclass"], r["metric"], r["k"]): r["value"]
                 for r in rows if r["threshold_m"] is None}
        methods = sorted({key[0] for key in point})
        out = []
        for (a, cls, sc, metric, k), va in point.items():
            for b in methods:
                if b == a or (b, cls, sc, metric, k) not in point:
                    continue
                vb = point[(b, cls, sc, metric, k)]
                d = None if va is None or vb is None else va - vb
                ra = self.values.get((a, cls, sc, metric, k, None))
                rb = self.values.get((b, cls, sc, metric, k, None))
                ci = (None, None, None) if d is None or ra is None or rb is None else \
                    interval(ra - rb, self.cfg.level)
                out.append({"method": a, "versus": b, "class": cls, "subclass": sc,
                            "metric": metric, "k": k, "value": d, "ci_low": ci[0],
                            "ci_high": ci[1], "se": ci[2]})
        return pa.Table.from_pylist(out, schema=METRIC_DIFFERENCES)

    def summary(self) -> dict:
        return {"unit": self.cfg.unit.value, "clusters": self.n_clusters,
                "resamples": self.cfg.resamples, "seed": self.cfg.seed}


def _averages(vals: dict[tuple, np.ndarray], horizon: int) -> dict[tuple, np.ndarray]:
    """The threshold averages and `mean` subclass of one method's resamples, as
    `metrics._averages` builds the rows (NaN where a part is undefined)."""
    groups: dict[tuple, list] = {}
    for (sc, metric, k, thr), v in vals.items():
        groups.setdefault((sc, metric, k), []).append(v)
    avg = {(sc, metric, k, None): np.mean(vs, axis=0) for (sc, metric, k), vs in groups.items()}
    if horizon == 0:
        return avg
    mean = {}
    for (sc, metric, k, thr), v in list(vals.items()) + list(avg.items()):
        if sc in SUBCLASSES:
            mean.setdefault((MEAN, metric, k, thr), []).append(v)
    return avg | {key: np.mean(vs, axis=0) if len(vs) == 3 else np.full(vs[0].shape, math.nan)
                  for key, vs in mean.items()}
