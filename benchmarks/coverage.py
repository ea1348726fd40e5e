"""Coverage of `fd evaluate --bootstrap`'s 95 % intervals on M simulated worlds.

Each world is an `fd synth` world of the default configuration (motion mix, duration, LiDAR)
except its size: 5 scenes of which the last 4 are `val` (`val_fraction` 0.75), so its val
split has the default world's 4 val scenes; only the seed differs between worlds (seeds 1 … M).
A scene depends only on (seed, scene index), so these val scenes are drawn like the default
world's. On each: `fd prepare`, the simulated detector (seed = the world's seed), the
constant-position and constant-velocity baselines, then `fd evaluate` with B resamples for
each unit: scene, segment (`--segment-length` keyframes) and single keyframe (segment length
1). The point clouds are deleted after `fd prepare` (the baselines need none).

The "truth" of a metric is its mean over the M worlds' point estimates; an interval covers
when it contains it. Coverage = the fraction of worlds whose interval covers (the sampling
variation of the mean itself adds ≈ 1/M of the variance: negligible against the intervals'
own error at M = 30). Also printed: the standard deviation over worlds of each point
estimate and of the paired difference cv − cp, against the mean bootstrap standard errors, and
the val scenes needed to resolve a 1-point paired difference at 95 % (1.96 · sd · √(4 / n)
≤ 1 point).

    nice -n 10 python benchmarks/coverage.py --worlds ws/coverage --m 30 [--resamples 1000]

Worlds are built once and reused (a world folder with predictions is complete); the
evaluation of each world is rerun. The table is also written to WORLDS/coverage.json.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from baselines.constant import Baseline, write_baselines
from pipeline.evaluate import GroundTruth, evaluate_workspace, read_predictions
from pipeline.evaluate.config import make_bootstrap
from pipeline.prepare import prepare_workspace
from pipeline.simdet import SimDetConfig, SimVelocity, write_simdet
from pipeline.synth import SynthConfig, synthesize

SCENES, VAL_FRACTION = 5, 0.75  # 4 val scenes, as the default world's 20 × 0.2
PREDICTIONS = "predictions/simdet-baselines.parquet"


def build_world(root: Path, seed: int, workers: int = 1) -> Path:
    """Workspace root/w<seed> with simdet + cp/cv predictions on its val split (reused)."""
    ws = root / f"w{seed:03d}"
    if (ws / PREDICTIONS).exists():
        return ws
    cfg = SynthConfig(scenes=SCENES, seed=seed, val_fraction=VAL_FRACTION)
    data = ws / "dataset"
    if not (data / cfg.version / "scene.json").exists():
        synthesize(cfg, data, workers=workers, overwrite=True, progress=False)
    if not (ws / "prepare.json").exists():
        prepare_workspace(data, cfg.version, ws, workers=workers, progress=False)
    shutil.rmtree(data / "samples", ignore_errors=True)  # point clouds: not needed any more
    shutil.rmtree(data / "sweeps", ignore_errors=True)
    det = ws / "detections" / "simdet.parquet"
    if not det.exists():
        write_simdet(ws, det, split="val",
                     config=SimDetConfig(seed=seed, velocity=SimVelocity.CENTRAL))
    write_baselines(ws, "simdet", [Baseline.CP, Baseline.CV], ws / PREDICTIONS, split="val")
    return ws


def second_detector(ws: Path, seed: int) -> Path:
    """W/predictions/simdet2-baselines.parquet: cv on a second simulated detector (seed
    1000 + the world's), a method as good as simdet+cv but with its own errors. Both with the
    central-difference velocity (`--velocity central`; the default became past-only while
    the worlds were built with the central one); one made otherwise is made again."""
    out = ws / "predictions" / "simdet2-baselines.parquet"
    det = ws / "detections" / "simdet2.parquet"
    made = json.loads(det.with_suffix(".json").read_text())["config"] if det.exists() else {}
    if not out.exists() or made.get("velocity", "central") != "central":
        write_simdet(ws, det, split="val", config=SimDetConfig(
            method="simdet2", seed=1000 + seed, velocity=SimVelocity.CENTRAL))
        write_baselines(ws, "simdet2", [Baseline.CV], out, split="val")
        (ws / "coverage_eval.json").unlink(missing_ok=True)
    return out


ROWS = [(cls, sub, metric, 1) for cls in ("car", "pedestrian")
        for sub, metric in (("mean", "AP_f"), ("all", "AP_f"), ("mean", "AP_det"), ("all", "ADE"))]
METHODS = ("simdet+cv", "simdet+cp")
PAIRS = (("simdet+cv", "simdet+cp"), ("simdet2+cv", "simdet+cv"))


def evaluate_world(ws: Path, units: dict) -> dict:
    """{unit: {(method, cls, sub, metric, k): (value, low, high, se)}} of one world, the
    pairs' paired differences among the methods."""
    seed = int(ws.name[1:])
    gt = GroundTruth.from_workspace(ws)
    table = pa.concat_tables([read_predictions(ws / PREDICTIONS),
                              read_predictions(second_detector(ws, seed))])
    out = {}
    for unit, boot in units.items():
        res = evaluate_workspace(ws, table, bootstrap=boot, gt=gt, ks=(1,))
        rows = {(r["method"], r["class"], r["subclass"], r["metric"], r["k"]): r
                for r in res.metrics.filter(pc.is_null(res.metrics["threshold_m"])).to_pylist()}
        diffs = {(r["method"], r["versus"], r["class"], r["subclass"], r["metric"], r["k"]): r
                 for r in res.differences.to_pylist()}
        vals = {}
        for cls, sub, metric, k in ROWS:
            for m in METHODS:
                r = rows[(m, cls, sub, metric, k)]
                vals[(m, cls, sub, metric, k)] = (r["value"], r["ci_low"], r["ci_high"], r["se"])
            for a, b in PAIRS:
                r = diffs[(a, b, cls, sub, metric, k)]
                vals[(f"{a} − {b}", cls, sub, metric, k)] = (r["value"], r["ci_low"],
                                                              r["ci_high"], r["se"])
        out[unit] = vals
        out["clusters " + unit] = res.summary["bootstrap"]["clusters"]
    return out


def _nan(x) -> float:
    return math.nan if x is None else float(x)


def print_study(per_world: list[dict], units: list[str], args) -> None:
    """The coverage table (markdown), the spread against the standard errors and the val
    scenes a 1-point paired mAP_f difference needs; last line JSON."""
    m = len(per_world)
    keys = list(per_world[0][units[0]])
    table = {}
    print(f"\n{m} worlds, B = {args.resamples}; clusters per world: " + ", ".join(
        f"{u} {np.mean([w['clusters ' + u] for w in per_world]):.0f}" for u in units))
    print("\n| quantity | mean over worlds | sd over worlds | " + " | ".join(
        f"{u}: coverage / mean se" for u in units) + " |")
    print("|---|---:|---:|" + "---:|" * len(units))
    for key in keys:
        v = np.array([_nan(w[units[0]][key][0]) for w in per_world])
        if np.isnan(v).any():
            continue
        truth, sd = float(v.mean()), float(v.std(ddof=1))
        cells = []
        for u in units:
            lo = np.array([_nan(w[u][key][1]) for w in per_world])
            hi = np.array([_nan(w[u][key][2]) for w in per_world])
            se = np.array([_nan(w[u][key][3]) for w in per_world])
            ok = ~np.isnan(lo)
            cov = float(((lo <= truth) & (truth <= hi))[ok].mean()) if ok.any() else math.nan
            cells.append((cov, float(np.nanmean(se)) if ok.any() else math.nan, int(ok.sum())))
        name = " ".join(map(str, key))
        table[name] = {"mean": truth, "sd": sd, "units": {
            u: {"coverage": c[0], "mean_se": c[1], "n": c[2]} for u, c in zip(units, cells)}}
        scale = 1.0 if key[3] == "ADE" else 100.0
        print(f"| {key[0]} {key[1]} {key[2]} {key[3]} K={key[4]} | {scale * truth:.2f} | "
              f"{scale * sd:.2f} | " + " | ".join(
                  f"{100 * c[0]:.0f} % / {scale * c[1]:.2f}" + (f" (n={c[2]})" if c[2] < m else "")
                  for c in cells) + " |")
    summary = {}
    for u in units:
        for what, sel in (("AP rows", ("AP_f", "AP_det")), ("all rows", ("AP_f", "AP_det", "ADE"))):
            c = [t["units"][u]["coverage"] for name, t in table.items()
                 if name.split()[-2] in sel and not math.isnan(t["units"][u]["coverage"])]
            summary.setdefault(u, {})[what] = float(np.mean(c))
    print("\nmean coverage: " + "; ".join(
        f"{u} " + ", ".join(f"{100 * v:.1f} % ({w})" for w, v in d.items())
        for u, d in summary.items()))
    need = {}
    for a, b in PAIRS:
        for cls in ("car", "pedestrian"):
            key = f"{a} − {b} {cls} mean AP_f 1"
            if key in table:
                sd = 100 * table[key]["sd"]
                need[key] = {"sd_points_4_scenes": sd,
                             "val_scenes_for_1_point": math.ceil(4 * (1.96 * sd) ** 2)}
    print("\nval scenes for a 1-point paired mAP_f difference at 95 % "
          "(4 · (1.96 · sd over worlds of the 4-scene difference / 1 point)²):")
    for key, v in need.items():
        print(f"  {key}: sd {v['sd_points_4_scenes']:.2f} points → "
              f"{v['val_scenes_for_1_point']} scenes")
    path = args.worlds / "coverage.json"
    path.write_text(json.dumps({"worlds": m, "resamples": args.resamples, "table": table,
                                "mean_coverage": summary, "resolve_1_point": need}, indent=1))
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=Path, required=True, help="folder of the world workspaces")
    ap.add_argument("--m", type=int, default=30)
    ap.add_argument("--build-only", action="store_true")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="evaluate the worlds of seeds 1 … M that are built, build none")
    ap.add_argument("--descending", action="store_true",
                    help="build from seed M down, skipping worlds another builder has begun")
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--segment-length", type=int, default=8)
    args = ap.parse_args()
    t0 = time.perf_counter()
    seeds = range(args.m, 0, -1) if args.descending else range(1, args.m + 1)
    for seed in [] if args.evaluate_only else seeds:
        t1 = time.perf_counter()
        if args.descending and (args.worlds / f"w{seed:03d}").exists() and not (
                args.worlds / f"w{seed:03d}" / PREDICTIONS).exists():
            break  # the ascending builder is on it: the two have met
        build_world(args.worlds, seed)
        print(f"world {seed}/{args.m} ready in {time.perf_counter() - t1:.0f} s "
              f"(total {time.perf_counter() - t0:.0f} s)", flush=True)
    if args.build_only:
        return
    worlds = [args.worlds / f"w{seed:03d}" for seed in range(1, args.m + 1)]
    worlds = [w for w in worlds if (w / PREDICTIONS).exists()]
    print(f"evaluating {len(worlds)} worlds", flush=True)
    units = {"scene": make_bootstrap(args.resamples, "scene", seed=0),
             f"segment {args.segment_length}": make_bootstrap(
                 args.resamples, "segment", args.segment_length, seed=0),
             "keyframe": make_bootstrap(args.resamples, "segment", 1, seed=0)}
    per_world = []
    for w in worlds:
        t1 = time.perf_counter()
        per_world.append(cached_evaluation(w, units, args))
        print(f"{w.name} evaluated in {time.perf_counter() - t1:.0f} s", flush=True)
    print_study(per_world, list(units), args)


def cached_evaluation(ws: Path, units: dict, args) -> dict:
    """evaluate_world, kept in W/coverage_eval.json for the same B and segment length (the
    evaluation is deterministic: same seed, same resamples)."""
    path = ws / "coverage_eval.json"
    tag = {"resamples": args.resamples, "segment_length": args.segment_length}
    second_detector(ws, int(ws.name[1:]))  # (re)made first: it drops a stale cache
    if path.exists():
        saved = json.loads(path.read_text())
        if saved["tag"] == tag:
            return {u: ({tuple(json.loads(k)): tuple(v) for k, v in d.items()}
                        if isinstance(d, dict) else d) for u, d in saved["result"].items()}
    res = evaluate_world(ws, units)
    path.write_text(json.dumps({"tag": tag, "result": {
        u: ({json.dumps(list(k)): list(v) for k, v in d.items()} if isinstance(d, dict) else d)
        for u, d in res.items()}}))
    return res


if __name__ == "__main__":
    main()
