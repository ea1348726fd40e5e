"""FutureDet decoding and association settings, scored side by side from one network pass.

The network runs once over the split with the lowest future-step score threshold of the
sweep; every combination of future threshold, constant-velocity hypothesis rule, ranking
rule, car gate and number of warp-mode rollouts then filters those peaks (exactly what `fd infer --set decode.…` would decode: per step
and class the top `max_per_class` local maxima above the threshold), associates them and is
scored with `fd evaluate`'s paper profile, all combinations in one evaluation. Tune on the
train split, report on val.

    python benchmarks/decode_sweep.py --run RUN --data WORKSPACE --split train \\
        --future-thresholds 0.1,0.05 --cv fallback,always --ranks last,mean --gates-car 2 --every 4
"""

from __future__ import annotations

import argparse
import itertools
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from futuredet.association import ranks_within
from futuredet.config import CvHypothesis, Method, RankMode
from futuredet.frames import load_frames, transform_boxes
from futuredet.infer import load_run, predict, predictions_table
from pipeline.classes import KS
from pipeline.evaluate import MEAN, GroundTruth, evaluate, make_config
from pipeline.io import write_parquet_atomic
from pipeline.schemas import HORIZON_STEPS, SUBCLASSES
from pipeline.workspace import Workspace


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v]


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def filter_peaks(res: list[dict], threshold: float, max_per_class: int) -> list[dict]:
    """One frame's decoded steps → the same with steps ≥ 1 cut to peaks above `threshold`,
    at most `max_per_class` per class (the highest)."""
    out = [res[0]]
    for r in res[1:]:
        rank = ranks_within(r["labels"], r["scores"]) if len(r["scores"]) else np.zeros(0, int)
        keep = (r["scores"] > threshold) & (rank < max_per_class)
        out.append({k: v[keep] for k, v in r.items()})
    return out


def multi_hypothesis_share(table: pa.Table, cls: str) -> float:
    """Share of the current detections of `cls` with more than one hypothesis."""
    t = table.filter(pc.and_(pc.equal(table["class"], cls), pc.equal(table["step"], 0)))
    counts = t.group_by(["sample_token", "detection_id"]).aggregate([("hypothesis", "count")])
    n = counts["hypothesis_count"].to_numpy()
    return float((n > 1).mean()) if len(n) else float("nan")


def peak_coverage(frames, results, gt: GroundTruth, cls_index: int = 0, cls: str = "car",
                  range_m: float = 50.0) -> None:
    """Print, per motion subclass of the `cls` objects of the swept keyframes, how close the
    nearest last-step peak comes to the true final centre (whatever its score, down to the
    lowest swept threshold), and the share with a peak within 1 / 2 / 4 m: whether the model
    places a future there at all, before association and ranking."""
    pos = {t: i for i, t in enumerate(gt.samples.tokens)}
    sub = gt.subclass(HORIZON_STEPS)
    subs, dists, scores = [], [], []
    for frame, res in zip(frames, results):
        last = res[-1]
        sel = last["labels"] == cls_index
        peaks = transform_boxes(last["boxes"][sel].astype(np.float64), frame.lidar_to_global)
        score = last["scores"][sel]
        tracks = np.flatnonzero((gt.sample_idx == pos[frame.sample_token]) & (gt.cls == cls)
                                & (gt.ego_dist_m < range_m) & (gt.num_points > 0))
        final = gt.boxes[tracks, HORIZON_STEPS, :2]
        ok = np.isfinite(final).all(1)
        tracks, final = tracks[ok], final[ok]
        if len(peaks):
            d = np.linalg.norm(final[:, None] - peaks[None, :, :2], axis=-1)
            j = d.argmin(1)
            dists.append(d[np.arange(len(tracks)), j])
            scores.append(score[j])
        else:
            dists.append(np.full(len(tracks), np.inf))
            scores.append(np.zeros(len(tracks)))
        subs.append(sub[tracks])
    subs, dists, scores = (np.concatenate(v) for v in (subs, dists, scores))
    print(f"\n{cls}: nearest last-step peak to the true final centre (swept keyframes)")
    print(f"{'subclass':<10} {'n':>5} {'median m':>9} {'≤1 m':>6} {'≤2 m':>6} {'≤4 m':>6} "
          f"{'score of the ≤2 m ones (median)':>32}")
    for name in SUBCLASSES:
        d, s = dists[subs == name], scores[subs == name]
        if not len(d):
            continue
        near = d <= 2
        med_s = f"{np.median(s[near]):.3f}" if near.any() else "-"
        print(f"{name:<10} {len(d):>5} {np.median(d):>9.2f} {100 * (d <= 1).mean():>5.0f}% "
              f"{100 * near.mean():>5.0f}% {100 * (d <= 4).mean():>5.0f}% {med_s:>32}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a FutureDet training run")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--future-thresholds", type=_floats, default=[0.1, 0.05])
    ap.add_argument("--cv", default="fallback,always",
                    help="constant-velocity hypothesis rules (fallback, always)")
    ap.add_argument("--ranks", default="last", help="hypothesis ranking rules (last, first, "
                    "mean, product)")
    ap.add_argument("--cv-first-below", type=_floats, default=[0.0],
                    help="decode.cv_first_below values (with always)")
    ap.add_argument("--gates-car", type=_floats, default=[2.0], help="car backcast gates (m)")
    ap.add_argument("--mode-beams", type=_ints, default=[0],
                    help="decode.mode_beam values (warp-mode rollouts per detection)")
    ap.add_argument("--every", type=int, default=1,
                    help="score every n-th keyframe of the split only (a quicker sweep)")
    ap.add_argument("--coverage", action="store_true",
                    help="also print how close the last-step peaks come to the true futures")
    ap.add_argument("--out", type=Path, help="write the metrics of every setting here (.parquet)")
    args = ap.parse_args()

    cfg, model = load_run(args.run)
    if cfg.method is not Method.FUTUREDET:
        raise SystemExit(f"{args.run} is a {cfg.method.value} run; the sweep is for FutureDet")
    rules = [CvHypothesis(v) for v in args.cv.split(",")]
    ranks = [RankMode(v) for v in args.ranks.split(",")]
    base_max = cfg.decode.max_per_class
    beams = args.mode_beams
    wide = replace(cfg, decode=replace(cfg.decode, max_per_class=3 * base_max,
                                       future_score_threshold=min(args.future_thresholds),
                                       mode_beam=max(beams)))
    frames = load_frames(Workspace(args.data), wide, args.split)[::max(args.every, 1)]
    t0 = time.perf_counter()
    results, _ = predict(model, frames, wide, progress=True)
    print(f"network + decoding: {len(frames)} frames in {time.perf_counter() - t0:.0f} s")

    cut = {thr: [filter_peaks(r, thr, base_max) for r in results]
           for thr in args.future_thresholds}
    tables, names = [], []
    for thr, rule, rank, gate, tau, beam in itertools.product(
            args.future_thresholds, rules, ranks, args.gates_car, args.cv_first_below, beams):
        if tau > 0 and rule is not CvHypothesis.ALWAYS:
            continue
        name = (f"thr{thr:g}-{rule.value}-{rank.value}-gate{gate:g}" + (f"-cv<{tau:g}" if tau else "")
                + (f"-beam{beam}" if beam else ""))
        c = replace(cfg, decode=replace(cfg.decode, future_score_threshold=thr,
                                        cv_hypothesis=rule, rank=rank,
                                        gate_m=replace(cfg.decode.gate_m, car=gate),
                                        cv_first_below=tau, mode_beam=beam))
        tables.append(predictions_table(frames, cut[thr], c, name))
        names.append(name)
    gt = GroundTruth.from_workspace(args.data)
    if args.coverage:
        peak_coverage(frames, results, gt)
    res = evaluate(gt, pa.concat_tables(tables), make_config(),
                   sample_tokens=[f.sample_token for f in frames])
    if args.out:
        write_parquet_atomic(res.metrics, args.out)

    cols = [("car", "static"), ("car", "linear"), ("car", "nonlinear"), ("car", MEAN),
            ("pedestrian", "nonlinear"), ("pedestrian", MEAN)]
    head = " | ".join(f"{c[:3]} {s[:6]} K1/K5" for c, s in cols)
    print(f"AP_f (%), split {args.split}; multi = share of car detections with > 1 hypothesis")
    print(f"{'setting':<40} | {head} | multi")
    for name, table in zip(names, tables):
        cells = []
        for cls, sub in cols:
            k1, k5 = (100 * res.value("AP_f", method=name, cls=cls, subclass=sub, k=k)
                      for k in KS)
            cells.append(f"{k1:5.1f} / {k5:5.1f}".ljust(len(f"{cls[:3]} {sub[:6]} K1/K5")))
        multi = 100 * multi_hypothesis_share(table, "car")
        print(f"{name:<40} | " + " | ".join(cells) + f" | {multi:4.1f} %")


if __name__ == "__main__":
    main()
