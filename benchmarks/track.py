"""`fd track` at nuScenes-val size beside a reference: CenterPoint's tracker loop as published
(per-detection Python dictionaries, one greedy pass per keyframe; tests/pub_tracker.py), on the
same detections. Run from the repository root:

    python -m benchmarks.track [--scenes 150] [--frames 40] [--per-frame 100] [--reference-scenes 15]

Prints detections per second of both, their ratio, and checks that both give the same tracks
on the scenes the reference runs (the reference is slow: it runs on the first scenes only).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pyarrow as pa

from baselines.tracking import TrackerConfig, track
from pipeline.schemas import DETECTIONS
from tests.pub_tracker import pub_tracker


def make_case(scenes: int, frames: int, per_frame: int, seed: int = 0) -> tuple[pa.Table, pa.Table]:
    """Objects moving with constant velocity (60 % parked), detected with noise, shuffled order."""
    rng = np.random.default_rng(seed)
    s_rows, d_rows = [], []
    for sc in range(scenes):
        p0 = rng.uniform(-50, 50, (per_frame, 2))
        v = rng.normal(0, 5, (per_frame, 2)) * (rng.random((per_frame, 1)) < 0.4)
        cls = np.where(rng.random(per_frame) < 0.7, "car", "pedestrian")
        v[cls == "pedestrian"] *= 0.25
        for f in range(frames):
            tok = f"{sc:03d}-{f:03d}"
            s_rows.append((tok, f"scene-{sc:04d}", f, 1_000_000 * sc * 100 + 500_000 * f))
            xy = p0 + v * 0.5 * f + rng.normal(0, 0.15, (per_frame, 2))
            vel = v + rng.normal(0, 0.3, (per_frame, 2))
            score = rng.random(per_frame)
            for i in rng.permutation(per_frame):
                d_rows.append((tok, int(i), cls[i], *xy[i], *vel[i], score[i]))
    samples = pa.table({
        "sample_token": [r[0] for r in s_rows], "scene_name": [r[1] for r in s_rows],
        "frame_idx": pa.array([r[2] for r in s_rows], pa.int32()),
        "timestamp_us": pa.array([r[3] for r in s_rows], pa.int64())})
    cols = list(zip(*d_rows))
    n = len(d_rows)
    det = pa.table({
        "method": ["bench"] * n, "sample_token": cols[0], "detection_id": cols[1],
        "class": cols[2], "x_m": cols[3], "y_m": cols[4], "z_m": np.zeros(n),
        "w_m": np.full(n, 1.9), "l_m": np.full(n, 4.5), "h_m": np.full(n, 1.6),
        "yaw_rad": np.zeros(n), "vx_mps": cols[5], "vy_mps": cols[6], "score": cols[7]},
    ).cast(DETECTIONS)
    return det, samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=150)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--per-frame", type=int, default=100)
    ap.add_argument("--reference-scenes", type=int, default=15)
    args = ap.parse_args()
    det, samples = make_case(args.scenes, args.frames, args.per_frame)
    cfg = TrackerConfig()
    t0 = time.perf_counter()
    tracks, summary = track(det, samples, cfg)
    fd_s = time.perf_counter() - t0
    n = det.num_rows
    print(f"fd track: {n} detections, {args.scenes * args.frames} keyframes, "
          f"{summary.tracks} tracks in {fd_s:.2f} s = {n / fd_s:,.0f} detections/s")

    sub_tok = set(samples.column("sample_token").to_pylist()[: args.reference_scenes * args.frames])
    mask = pa.array([t in sub_tok for t in det.column("sample_token").to_pylist()])
    sub_det, sub_s = det.filter(mask), samples.slice(0, args.reference_scenes * args.frames)
    t0 = time.perf_counter()
    ref = pub_tracker(sub_det, sub_s, {"car": cfg.gate_m.car, "pedestrian": cfg.gate_m.pedestrian},
                      cfg.max_age)
    ref_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    mine, _ = track(sub_det, sub_s, cfg)
    sub_fd_s = time.perf_counter() - t0
    got = {(r["sample_token"], r["detection_id"]): r["track_id"] for r in mine.to_pylist()}
    same = got == ref
    m = sub_det.num_rows
    print(f"reference loop: {m} detections in {ref_s:.2f} s = {m / ref_s:,.0f} detections/s; "
          f"fd on the same: {sub_fd_s:.2f} s; ratio {ref_s / sub_fd_s:.1f}×; "
          f"identical tracks: {same}")
    if not same:
        raise SystemExit("fd track and the reference loop disagree")


if __name__ == "__main__":
    main()
