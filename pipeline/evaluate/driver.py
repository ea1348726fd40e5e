"""The evaluation driver: the evaluated samples, per class the GT and detections that take part,
matching per K, scoring per threshold pair, then metrics (docs/metric.md)."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.classes import CLASSES, KS
from pipeline.errors import FdInputError
from pipeline.evaluate.bootstrap import Bootstrap
from pipeline.evaluate.config import (
    ALL,
    BootstrapConfig,
    ClassConfig,
    EvalConfig,
    IncompleteFuture,
    Profile,
    TopKRule,
    make_config,
)
from pipeline.evaluate.ground_truth import GroundTruth, Samples
from pipeline.evaluate.matches import MatchPart, MatchParts
from pipeline.evaluate.matching import greedy_match, padded, reference_topk
from pipeline.evaluate.metrics import class_rows
from pipeline.evaluate.predictions import Hypotheses, load_hypotheses, read_predictions
from pipeline.evaluate.result import EvalResult, Timings, check_eval_out
from pipeline.evaluate.seeds import seed_tables
from pipeline.io import atomic_dir, write_json_atomic, write_parquet_atomic
from pipeline.schemas import HORIZON_STEPS, METRICS, SUBCLASSES, listed_sample_index


@dataclass(frozen=True)
class ClassTruth:
    """The G ground-truth trajectories of one class that take part in matching."""

    idx: np.ndarray  # (G,) GroundTruth rows
    status: np.ndarray  # (G,) int8: 1 counts (positive), 2 ignored (matchable, not counted)
    subclass: np.ndarray  # (G,) int8 code at the horizon, −1 if none
    xy: np.ndarray  # (G, 7, 2) centres per step, m

    def positives(self) -> dict[str, int]:
        """Positives overall (`all`) and per subclass."""
        pos = self.status == 1
        out = {ALL: int(pos.sum())}
        for i, sc in enumerate(SUBCLASSES):
            out[sc] = int((pos & (self.subclass == i)).sum())
        return out

    def lookup(self) -> ClassTruth:
        """Itself, or with G = 0 one dummy row (unmatched detections index GT 0)."""
        if self.idx.size:
            return self
        return ClassTruth(np.full(1, -1), np.zeros(1, np.int8), np.full(1, -1, np.int8),
                          np.full((1,) + self.xy.shape[1:], np.nan))


@dataclass(frozen=True)
class ClassDetections:
    """The n detections of one class that are evaluated, in matching order."""

    idx: np.ndarray  # (n,) Hypotheses detections, by (method, sample), score desc, id asc
    grp: np.ndarray  # (n,) group = method · S + sample
    rank: np.ndarray  # (n,) rank within the group
    summary: dict  # counts of the selection


@dataclass(frozen=True)
class ClassResult:
    """The outcome of one class: its match parts (K, threshold order) and its summary."""

    parts: list[MatchPart]
    truth: ClassTruth
    positives: dict[str, int]
    ground_truth: dict
    predictions: dict


def class_truth(gt: GroundTruth, config: EvalConfig, in_eval: np.ndarray,
                cc: ClassConfig) -> ClassTruth:
    """GT of class `cc` in the evaluated samples, in range, with enough points; complete
    futures count, incomplete ones are ignored or dropped (docs/metric.md "Filters",
    "Incomplete futures")."""
    h = config.horizon_steps
    base = in_eval[gt.sample_idx] & (gt.cls == cc.name.value) \
        & (gt.num_points >= config.min_points) & (gt.ego_dist_m < cc.range_m)
    status = np.zeros(gt.cls.shape[0], np.int8)
    if h == 0:
        status[base] = 1
    else:
        complete = gt.steps_available > h
        if config.min_annotations_after:
            complete &= gt.annotations_after >= config.min_annotations_after
        status[base & complete] = 1
        if config.incomplete_future is IncompleteFuture.IGNORE:
            status[base & ~complete] = 2
    idx = np.flatnonzero(status > 0)
    return ClassTruth(idx, status[idx], gt.subclass_codes(h)[idx], gt.boxes[idx][:, :, :2])


def class_detections(hyps: Hypotheses, s: Samples, cc: ClassConfig,
                     max_boxes_per_sample: int) -> ClassDetections:
    """Detections of class `cc` whose rank-0 step-0 centre is in range, at most
    `max_boxes_per_sample` per (method, sample) by score (docs/metric.md "Filters")."""
    name = cc.name.value
    d_all = np.flatnonzero(hyps.cls == name)
    xy0 = hyps.xy(0, hyps.first[d_all])
    ego = s.ego_xy[hyps.sample_idx[d_all]]
    in_range = np.hypot(xy0[:, 0] - ego[:, 0], xy0[:, 1] - ego[:, 1]) < cc.range_m
    d_idx = d_all[in_range]
    grp = hyps.method[d_idx] * s.tokens.size + hyps.sample_idx[d_idx]
    # matching order within a group: score desc, detection_id asc
    order = np.lexsort((hyps.detection_id[d_idx], -hyps.score[d_idx], grp))
    d_idx, grp = d_idx[order], grp[order]
    g_start = np.r_[True, grp[1:] != grp[:-1]] if grp.size else np.zeros(0, bool)
    starts = np.flatnonzero(g_start)
    rank = np.arange(grp.size) - np.repeat(starts, np.diff(np.r_[starts, grp.size]))
    capped = rank < max_boxes_per_sample
    summary = {"detections": int(d_all.size), "out_of_range": int((~in_range).sum()),
               "over_max_boxes_per_sample": int((~capped).sum()),
               "evaluated": int(capped.sum())}
    return ClassDetections(d_idx[capped], grp[capped], rank[capped], summary)


def _score(hyps: Hypotheses, hyp_sub: np.ndarray, truth: ClassTruth, cand: np.ndarray,
           cand_ok: np.ndarray, matched: np.ndarray, h: int, fthr: float
           ) -> dict[str, np.ndarray]:
    """One threshold pair: TP/ignored from the current-frame match `matched` (n,) (local GT
    index, −1), then among the (n, K) candidates `cand` (valid where `cand_ok`) of each TP
    the one with the lowest FDE to its GT (docs/metric.md "Top-K"). Returns MatchPart arrays."""
    n = cand.shape[0]
    has = matched >= 0
    mg = np.maximum(matched, 0)
    ignored = has & (truth.status[mg] == 2)
    tp_det = has & ~ignored
    ev = cand[:, 0].copy()
    ade = np.full(n, np.nan)
    fde = np.full(n, np.nan)
    if h > 0:
        i = np.flatnonzero(tp_det)
        gxy = truth.xy[matched[i]][:, None, : h + 1, :]
        # (m, K, h + 1) errors of the candidates of the TPs against their GT
        err = np.hypot(hyps.x[cand[i]] - gxy[..., 0], hyps.y[cand[i]] - gxy[..., 1])
        best = np.argmin(np.where(cand_ok[i], err[:, :, h], np.inf), axis=1)
        ev[i] = cand[i, best]
        e_best = err[np.arange(i.size), best]
        ade[i] = e_best.mean(axis=1)
        fde[i] = e_best[:, h]
        tp_f = tp_det & (np.nan_to_num(fde, nan=np.inf) < fthr)
    else:
        tp_f = tp_det
    return {"hyp": ev, "gt": np.where(has, truth.idx[mg], -1), "tp_det": tp_det, "tp_f": tp_f,
            "ignored": ignored, "ade": ade, "fde": fde, "pred_subclass": hyp_sub[ev],
            "gt_subclass": np.where(has, truth.subclass[mg], -1).astype(np.int8)}


def evaluate_class(gt: GroundTruth, hyps: Hypotheses, hyp_sub: np.ndarray, config: EvalConfig,
                   ci: int, in_eval: np.ndarray) -> ClassResult:
    """Match and score class `config.classes[ci]` for every K and threshold pair.

    hyp_sub: (H,) subclass codes of all hypotheses; in_eval: (S,) evaluated samples."""
    s, h, cc = gt.samples, config.horizon_steps, config.classes[ci]
    truth = class_truth(gt, config, in_eval, cc)
    dets = class_detections(hyps, s, cc, config.max_boxes_per_sample)
    lookup = truth.lookup()
    # GT candidates per (method, sample) group: the same GT rows for every method
    gt_row_of_sample, _ = padded(gt.sample_idx[truth.idx], s.tokens.size)  # (S, W)
    gt_pad = np.tile(gt_row_of_sample, (len(hyps.methods), 1))  # row = method · S + sample
    first = hyps.first[dets.idx]
    n_d = dets.idx.size
    parts = []
    rank0_matched = None  # matching of the rank-0 step-0 boxes: the same for every K
    for k in config.ks:
        kk = np.minimum(hyps.count[dets.idx], k)  # (n,) candidates per detection
        cand = first[:, None] + np.arange(k)[None, :]  # (n, k) hypothesis indices
        cand_ok = np.arange(k)[None, :] < kk[:, None]
        cand = np.where(cand_ok, cand, first[:, None])
        if config.topk_rule is TopKRule.REFERENCE_GATED and k > 1 and h > 0:
            chosen = reference_topk(hyps, cand, cand_ok, dets.grp, dets.rank, gt_pad, truth.xy,
                                    h, cc)
            cand, cand_ok = chosen[:, None], np.ones((n_d, 1), bool)
            matched = greedy_match(dets.grp, dets.rank, hyps.xy(0, chosen), gt_pad,
                                   truth.xy[:, 0, :], cc.current_thresholds_m)  # (T, n)
        else:
            if rank0_matched is None:
                rank0_matched = greedy_match(dets.grp, dets.rank, hyps.xy(0, first), gt_pad,
                                             truth.xy[:, 0, :], cc.current_thresholds_m)
            matched = rank0_matched
        for t, (dthr, fthr) in enumerate(zip(cc.current_thresholds_m, cc.final_thresholds_m)):
            arrays = _score(hyps, hyp_sub, lookup, cand, cand_ok, matched[t], h, fthr)
            parts.append(MatchPart(cls=ci, k=k, threshold_m=dthr,
                                   final_threshold_m=fthr if h > 0 else np.nan, det=dets.idx,
                                   **arrays))
    positives = truth.positives()
    return ClassResult(parts, truth, positives,
                       ground_truth={"positives": positives,
                                     "ignored": int((truth.status == 2).sum())},
                       predictions=dets.summary)


def _scope(s: Samples, split: str | None, sample_tokens: Sequence[str] | None
           ) -> tuple[np.ndarray, str]:
    """(S,) evaluated samples and their description: `sample_tokens` if given, else the
    samples of `split` (every sample if None)."""
    if sample_tokens is not None:
        pos = {t: i for i, t in enumerate(s.tokens)}
        bad = [t for t in sample_tokens if t not in pos]
        if bad:
            raise FdInputError(f"{len(bad)} unknown sample token(s), e.g. {', '.join(bad[:3])}")
        in_eval = np.zeros(s.tokens.size, bool)
        in_eval[[pos[t] for t in sample_tokens]] = True
        return in_eval, f"{int(in_eval.sum())} given sample tokens"
    if split is not None:
        in_eval = s.split == split
        if not in_eval.any():
            known = ", ".join(sorted(set(s.split.tolist())))
            raise FdInputError(f"no sample of split {split!r} in the workspace; splits: {known}")
        return in_eval, f"split {split}"
    return np.ones(s.tokens.size, bool), "all samples"


def evaluate(gt: GroundTruth, predictions: pa.Table | Hypotheses, config: EvalConfig, *,
             split: str | None = None, allow_subset: bool = False,
             sample_tokens: Sequence[str] | None = None,
             seed_groups: Mapping[str, tuple[str, int]] | None = None) -> EvalResult:
    """Evaluate every method of `predictions` against `gt`.

    The evaluated samples are `sample_tokens` if given, else the samples of `split` (every
    sample if None). The table (all methods together) must cover all of them unless
    `allow_subset`, in which case the ground truth is restricted to the covered samples.
    `seed_groups`: method → (group, training seed); the result's `seeds` then holds the
    groups' metrics over seeds and their paired differences (`pipeline.evaluate.seeds`).
    """
    s = gt.samples
    h = config.horizon_steps
    cls_names = [c.name.value for c in config.classes]
    timings = Timings(load=0.0, match=0.0, metrics=0.0)
    with timings("load"):
        hyps = predictions if isinstance(predictions, Hypotheses) else \
            load_hypotheses(predictions, s, h, cls_names)
    in_eval, scope = _scope(s, split, sample_tokens)
    n_eval = int(in_eval.sum())
    summary: dict = {"scope": scope, "samples_in_scope": n_eval, "methods": {}}
    outside = ~in_eval[hyps.sample_idx]
    if outside.any():
        toks = sorted(set(s.tokens[hyps.sample_idx[outside]].tolist()))
        raise FdInputError(f"predictions hold {len(toks)} sample(s) outside {scope}, e.g. "
                           f"{', '.join(toks[:3])}")
    if not hyps.methods:
        raise FdInputError("predictions table is empty")
    # Coverage is a property of the table: a sample that some method predicts on, or that the
    # table lists as covered (a submission sample with only classes fd does not evaluate), is
    # covered; a method with no row there predicted nothing (cp-static skips moving-only samples).
    covered = np.zeros(s.tokens.size, bool)
    covered[hyps.sample_idx] = True
    covered[listed_sample_index(predictions, s.tokens)] = True
    for mi, name in enumerate(hyps.methods):
        summary["methods"][name] = {
            "samples_with_predictions": int(np.unique(hyps.sample_idx[hyps.method == mi]).size),
            "detections": int((hyps.method == mi).sum()),
            # 1: every detection has one hypothesis, so its K > 1 metrics equal K = 1
            "max_hypotheses": int(hyps.count[hyps.method == mi].max(initial=0))}
    n_cov = int((covered & in_eval).sum())
    if n_cov < n_eval and not allow_subset:
        raise FdInputError(f"predictions cover {n_cov} of the {n_eval} samples of {scope}; "
                           "pass --allow-subset to evaluate on the covered samples only")
    if allow_subset:
        in_eval = in_eval & covered
        summary["subset"] = (f"ground truth restricted to the {int(in_eval.sum())} covered "
                             f"samples of the {n_eval} in {scope}")
    summary["samples_evaluated"] = int(in_eval.sum())
    summary["ground_truth"] = {}
    boot = None if config.bootstrap is None else Bootstrap(config.bootstrap, s, in_eval)

    metric_rows: list[dict] = []
    parts: list[MatchPart] = []
    with timings("match"):
        hyp_sub = hyps.subclass_codes(s, h)
    for ci, name in enumerate(cls_names):
        with timings("match"):
            res = evaluate_class(gt, hyps, hyp_sub, config, ci, in_eval)
        summary["ground_truth"][name] = res.ground_truth
        summary.setdefault("predictions", {})[name] = res.predictions
        with timings("metrics"):
            metric_rows += class_rows(res.parts, hyps, name, res.positives, config)
        if boot is not None:
            with timings("bootstrap"):
                t = res.truth
                boot.add_class(res.parts, hyps, hyp_sub, name, gt.sample_idx[t.idx], t.status,
                               t.subclass, config)
        parts += res.parts
    differences = None
    if boot is not None:
        with timings("bootstrap"):
            metric_rows = boot.intervals(metric_rows)
            differences = boot.differences(metric_rows)
        summary["bootstrap"] = boot.summary()
    seeds = None
    if seed_groups:
        unknown = sorted(set(seed_groups) - set(hyps.methods))
        if unknown:
            raise FdInputError(f"seed groups name method(s) not evaluated: {', '.join(unknown)}")
        with timings("bootstrap"):
            seeds = seed_tables(metric_rows, seed_groups, boot and boot.values, config.bootstrap)
        summary["seed_groups"] = {m: list(g) for m, g in sorted(seed_groups.items())}
    with timings("metrics"):
        metrics = pa.Table.from_pylist(metric_rows, schema=METRICS)
    summary["timings_s"] = timings
    return EvalResult(metrics=metrics, config=config, summary=summary, differences=differences,
                      seeds=seeds, match_parts=MatchParts(parts, hyps, s, gt, tuple(cls_names)))


def evaluate_workspace(data: Path, predictions: Path | pa.Table, *, split: str | None = "val",
                       classes: Sequence[str] = CLASSES,
                       ks: Sequence[int] = KS, profile: Profile | str = Profile.PAPER,
                       horizon_steps: int = HORIZON_STEPS, allow_subset: bool = False,
                       max_range_m: float | None = None,
                       sample_tokens: Sequence[str] | None = None,
                       bootstrap: BootstrapConfig | None = None,
                       seed_groups: Mapping[str, tuple[str, int]] | None = None,
                       out: Path | None = None, gt: GroundTruth | None = None) -> EvalResult:
    """Evaluate a predictions (or detections) table/file/folder against a prepared workspace.

    With `out`, writes out/metrics.parquet, out/matches.parquet and out/evaluate.json (the
    resolved config and an input summary) as one set, after everything is computed: into a
    temp folder beside `out` that then replaces `out` whole (`pipeline.io.atomic_dir`), so
    `out` holds the previous set or the new one, never a mix. `out` must be new, empty or an
    evaluation folder (only those files). `gt` may be passed to reuse loaded ground truth
    (e.g. per-epoch validation). With `bootstrap`, the metrics carry intervals and
    out/metric_differences.parquet the paired method differences; with `seed_groups`
    (`evaluate`), out/seed_metrics.parquet and out/seed_differences.parquet.
    """
    config = make_config(profile, classes, ks, horizon_steps, max_range_m, bootstrap)
    if out is not None:
        check_eval_out(Path(out))
    t0 = time.perf_counter()
    if gt is None:
        gt = GroundTruth.from_workspace(Path(data))
    table = predictions if isinstance(predictions, pa.Table) else \
        read_predictions(Path(predictions))
    t_read = time.perf_counter() - t0
    result = evaluate(gt, table, config, split=split, allow_subset=allow_subset,
                      sample_tokens=sample_tokens, seed_groups=seed_groups)
    timings = result.summary["timings_s"]
    timings["load"] += t_read
    result.summary["data"] = str(data)
    result.summary["predictions"] = result.summary.get("predictions", {})
    result.summary["predictions_source"] = "<table>" if isinstance(predictions, pa.Table) \
        else str(predictions)
    if out is not None:
        with atomic_dir(Path(out)) as tmp:
            with timings("write"):
                write_parquet_atomic(result.metrics, tmp / "metrics.parquet")
                if result.differences is not None:
                    write_parquet_atomic(result.differences, tmp / "metric_differences.parquet")
                if result.seeds is not None:
                    for name, t in zip(("seed_metrics", "seed_differences"), result.seeds):
                        write_parquet_atomic(t, tmp / f"{name}.parquet")
                result.write_matches(tmp / "matches.parquet")
            write_json_atomic({"config": config, "summary": dict(
                result.summary, timings_s={k: round(v, 3) for k, v in timings.items()})},
                tmp / "evaluate.json")
    return result
