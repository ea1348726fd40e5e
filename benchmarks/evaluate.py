"""Benchmark `fd evaluate` on a nuScenes-val-sized case against nuscenes-devkit DetectionEval.

Case: 6019 samples (150 scenes of ~40 keyframes), ~10 ground-truth cars per sample with
complete 7-step futures (static / linear / turning), 100 predicted trajectories of 7 steps per
sample: 80 detections, 5 of them with 5 hypotheses. `fd evaluate` (CLI, subprocess; cars,
K = 1 and 5, all subclasses, writes metrics/matches) is timed end to end, then the devkit's
`DetectionEval.evaluate()` on the same step-0 boxes (EvalBoxes built beforehand, not timed).

    python benchmarks/evaluate.py [--samples 6019] [--skip-devkit] [--bootstrap 1000]

With `--bootstrap B` the same evaluation is run a second time with `--bootstrap B
--bootstrap-unit U` (default segment: 6019 / 8 → 753 segments of 8 keyframes; scene: 150
scenes) right after the first, and both are printed side by side with the
ratio of their wall and CPU times and each process's peak resident memory (goal: B = 1000 in
≤ 10× the time, ≤ 4 GB).

Also prints the CPU seconds of the `fd evaluate` process, its in-process stage timings
(load = read + validate, match, metrics, write incl. building the matches rows; from its
evaluate.json) and the 1-minute load average: wall times on a shared machine are only
comparable at similar load.

Last line: {"fd_s": …, "devkit_s": …, "ratio": …, "fd_peak_rss_mb": …, "fd_cpu_s": …,
"fd_stages_s": {…}, "load_avg_1m": …}
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.classes import KS
from pipeline.io import write_parquet_atomic
from pipeline.schemas import GT_BOXES, GT_TRACKS, PREDICTIONS

N_GT, N_DET, N_MULTI, K_MULTI = 10, 80, 5, 5


def build_case(n_samples: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    per_scene = 40
    tok = np.array([f"{i:032x}" for i in range(n_samples)], dtype=object)
    scene = np.arange(n_samples) // per_scene
    ts = (np.arange(n_samples) * 500_000).astype(np.int64)
    same_next = np.append(scene[1:], -1) == scene
    nxt = np.where(same_next, np.append(tok[1:], ""), "")
    ego = rng.uniform(-500, 500, (n_samples, 2))
    samples = pa.table({
        "sample_token": pa.array(tok, pa.string()),
        "scene_token": pa.array([f"scene{s}" for s in scene], pa.string()),
        "split": pa.array(["val"] * n_samples, pa.string()),
        "timestamp_us": pa.array(ts), "next_token": pa.array(nxt.astype(object), pa.string()),
        "ego_x_m": ego[:, 0], "ego_y_m": ego[:, 1],
    })
    # ground truth: N_GT cars per sample, 7-step futures
    n = n_samples * N_GT
    s_idx = np.repeat(np.arange(n_samples), N_GT)
    r = rng.uniform(3, 45, n)
    a = rng.uniform(-np.pi, np.pi, n)
    xy0 = ego[s_idx] + np.stack([r * np.cos(a), r * np.sin(a)], -1)
    kind = rng.choice(3, n, p=[0.6, 0.3, 0.1])  # static, linear, turning
    speed = np.where(kind == 0, 0.0, rng.uniform(3, 12, n))
    yaw = rng.uniform(-np.pi, np.pi, n)
    turn = np.where(kind == 2, rng.choice([-1, 1], n) * 0.4, 0.0)
    steps = np.arange(7)
    hd = yaw[:, None] + turn[:, None] * steps[None, :]
    dxy = np.stack([np.cos(hd), np.sin(hd)], -1) * (speed[:, None, None] * 0.5)
    traj = xy0[:, None, :] + np.concatenate([np.zeros((n, 1, 2)), np.cumsum(dxy[:, :-1], 1)], 1)
    vel = np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[:, None]
    inst = np.array([f"i{i}" for i in range(n)], dtype=object)
    tracks = pa.Table.from_pydict({
        "sample_token": tok[s_idx], "instance_token": inst, "annotation_token": inst,
        "category": ["vehicle.car"] * n, "class": ["car"] * n,
        "num_lidar_pts": np.full(n, 20, np.int32), "num_radar_pts": np.zeros(n, np.int32),
        "visibility": np.full(n, 4, np.int8),
        "ego_dist_m": np.hypot(*(xy0 - ego[s_idx]).T),
        "steps_available": np.full(n, 7, np.int8), "annotations_after": np.full(n, 10, np.int16),
        "complete": np.ones(n, bool), "subclass": [None] * n,
    }, schema=GT_TRACKS)
    rep = np.repeat(np.arange(n), 7)
    st = np.tile(steps, n)
    boxes = pa.Table.from_pydict({
        "sample_token": tok[s_idx[rep]], "instance_token": inst[rep], "step": st.astype(np.int8),
        "annotation_token": inst[rep], "timestamp_us": ts[s_idx[rep]] + st * 500_000,
        "x_m": traj[:, :, 0].ravel(), "y_m": traj[:, :, 1].ravel(), "z_m": np.zeros(n * 7),
        "w_m": np.full(n * 7, 1.9), "l_m": np.full(n * 7, 4.6), "h_m": np.full(n * 7, 1.7),
        "yaw_rad": hd.ravel(),
        "vx_mps": pa.array(np.where(st == 0, vel[rep, 0], np.nan), mask=st != 0),
        "vy_mps": pa.array(np.where(st == 0, vel[rep, 1], np.nan), mask=st != 0),
    }, schema=GT_BOXES)

    # predictions: per sample N_DET detections; the first ~8 are noisy copies of GT
    nd = n_samples * N_DET
    d_s = np.repeat(np.arange(n_samples), N_DET)
    d_j = np.tile(np.arange(N_DET), n_samples)
    is_tp = d_j < 8
    g = d_s * N_GT + np.minimum(d_j, N_GT - 1)
    noise = rng.normal(0, 0.4, (nd, 1, 2)) + rng.normal(0, 0.15, (nd, 7, 2)) * steps[None, :, None]
    fp_xy0 = ego[d_s] + rng.uniform(-45, 45, (nd, 2))
    fp_traj = fp_xy0[:, None, :] + rng.normal(0, 1, (nd, 1, 2)) * steps[None, :, None]
    ptraj = np.where(is_tp[:, None, None], traj[g] + noise, fp_traj)
    pyaw = np.where(is_tp[:, None], hd[g], rng.uniform(-np.pi, np.pi, (nd, 1)))
    score = np.where(is_tp, rng.uniform(0.3, 1.0, nd), rng.uniform(0.0, 0.7, nd))
    n_hyp = np.where(d_j < N_MULTI, K_MULTI, 1)
    hd_idx = np.repeat(np.arange(nd), n_hyp)
    hyp = np.concatenate([np.arange(c) for c in n_hyp]).astype(np.int16)
    spread = rng.normal(0, 1.0, (hd_idx.size, 1, 2)) * steps[None, :, None] * (hyp[:, None, None] > 0)
    htraj = ptraj[hd_idx] + spread
    H = hd_idx.size
    rep = np.repeat(np.arange(H), 7)
    st = np.tile(steps, H)
    di = hd_idx[rep]
    v0 = (htraj[:, 1] - htraj[:, 0]) / 0.5
    preds = pa.Table.from_pydict({
        "method": pa.DictionaryArray.from_arrays(np.zeros(H * 7, np.int32), ["bench"]).cast(pa.string()),
        "sample_token": tok[d_s[di]], "detection_id": d_j[di].astype(np.int64),
        "hypothesis": hyp[rep], "step": st.astype(np.int8), "class": pa.DictionaryArray.from_arrays(
            np.zeros(H * 7, np.int32), ["car"]).cast(pa.string()),
        "x_m": htraj[:, :, 0].ravel(), "y_m": htraj[:, :, 1].ravel(), "z_m": np.zeros(H * 7),
        "w_m": np.full(H * 7, 1.9), "l_m": np.full(H * 7, 4.6), "h_m": np.full(H * 7, 1.7),
        "yaw_rad": np.broadcast_to(pyaw[:, :1], (nd, 7))[di, st],
        "vx_mps": v0[rep, 0], "vy_mps": v0[rep, 1],
        "detection_score": score[di], "forecast_score": score[di] - 0.01 * hyp[rep],
    }, schema=PREDICTIONS)
    return samples, tracks, boxes, preds, {"tok": tok, "ego": ego, "traj": traj, "hd": hd, "s_idx": s_idx,
                                               "ptraj": ptraj, "pyaw": pyaw[:, 0], "score": score,
                                               "d_s": d_s, "vel": vel}


def devkit_seconds(case: dict) -> float:
    """DetectionEval.evaluate() on the step-0 boxes (same GT, rank-0 hypothesis per detection)."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval

    tok, ego = case["tok"], case["ego"]
    gt, pr = EvalBoxes(), EvalBoxes()
    gt_by, pr_by = {}, {}
    for i in range(case["traj"].shape[0]):
        s = case["s_idx"][i]
        x, y = case["traj"][i, 0]
        yaw = case["hd"][i, 0]
        gt_by.setdefault(tok[s], []).append(DetectionBox(
            sample_token=tok[s], translation=(x, y, 0.0), size=(1.9, 4.6, 1.7),
            rotation=(np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)), velocity=tuple(case["vel"][i]),
            ego_translation=(x - ego[s, 0], y - ego[s, 1], 0.0), num_pts=20,
            detection_name="car", detection_score=-1.0, attribute_name=""))
    for i in range(case["ptraj"].shape[0]):
        s = case["d_s"][i]
        x, y = case["ptraj"][i, 0]
        yaw = case["pyaw"][i]
        pr_by.setdefault(tok[s], []).append(DetectionBox(
            sample_token=tok[s], translation=(x, y, 0.0), size=(1.9, 4.6, 1.7),
            rotation=(np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)), velocity=(0.0, 0.0),
            ego_translation=(x - ego[s, 0], y - ego[s, 1], 0.0), num_pts=-1,
            detection_name="car", detection_score=float(case["score"][i]), attribute_name=""))
    for t in tok:
        gt.add_boxes(t, [b for b in gt_by.get(t, []) if b.ego_dist < 50])
        pr.add_boxes(t, [b for b in pr_by.get(t, []) if b.ego_dist < 50])
    ev = object.__new__(DetectionEval)
    ev.cfg = config_factory("detection_cvpr_2019")
    ev.gt_boxes, ev.pred_boxes, ev.verbose = gt, pr, False
    ev.sample_tokens = gt.sample_tokens
    t0 = time.perf_counter()
    metrics, _ = ev.evaluate()
    dt = time.perf_counter() - t0
    aps = {th: round(metrics.get_label_ap("car", th), 4) for th in (0.5, 1.0, 2.0, 4.0)}
    print(f"devkit DetectionEval.evaluate(): {dt:.2f} s, car AP by threshold {aps}")
    return dt


def _vm_hwm_mb(pid: int) -> float:
    """Peak resident memory of process `pid` since its exec (VmHWM), 0 if unknown."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def run_measured(cmd: list[str], log: Path) -> tuple[int, str, float, float, float]:
    """Run `cmd`; return (exit code, output, wall s, peak RSS MB, CPU s of the child).

    The peak is the child's own VmHWM, polled every 20 ms (it only grows, and the run ends
    with output writing well after the peak). `ru_maxrss` of a child spawned from this
    process would report this process's RSS when larger: the kernel records the spawning
    address space's high-water mark at exec.
    """
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        peak = 0.0
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            peak = max(peak, _vm_hwm_mb(proc.pid))
            time.sleep(0.02)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if peak == 0.0:  # no /proc: fall back to the (possibly inflated) rusage peak
        peak = usage.ru_maxrss / 1024
    return proc.returncode, log.read_text(), wall, peak, usage.ru_utime + usage.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=6019)
    ap.add_argument("--skip-devkit", action="store_true")
    ap.add_argument("--bootstrap", type=int, default=0,
                    help="also run with --bootstrap B and print the ratio")
    ap.add_argument("--bootstrap-unit", default="segment", choices=["segment", "scene"])
    args = ap.parse_args()
    t0 = time.perf_counter()
    samples, tracks, boxes, preds, case = build_case(args.samples)
    print(f"case: {args.samples} samples, {tracks.num_rows} GT cars, {preds.num_rows} prediction "
          f"rows ({preds.num_rows // 7} trajectories); built in {time.perf_counter() - t0:.1f} s")
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        for name, t in (("samples", samples), ("gt_tracks", tracks), ("gt_boxes", boxes)):
            write_parquet_atomic(t, ws / name / "bench.parquet")
        write_parquet_atomic(preds, ws / "predictions" / "bench.parquet")
        cmd = [sys.executable, "-m", "fd.cli", "evaluate", "--data", str(ws),
               "--predictions", str(ws / "predictions"), "--classes", "car", "--k", ",".join(map(str, KS)),
               "--out", str(Path(tmp) / "eval")]
        rc, output, fd_s, rss_mb, cpu_s = run_measured(cmd, Path(tmp) / "fd.log")
        print(output)
        if rc != 0:
            raise SystemExit(rc)
        boot = None
        if args.bootstrap:
            stages0 = json.loads((Path(tmp) / "eval" / "evaluate.json").read_text())[
                "summary"]["timings_s"]
            rc, out_b, b_s, b_rss, b_cpu = run_measured(
                cmd[:-2] + ["--bootstrap", str(args.bootstrap), "--bootstrap-unit",
                            args.bootstrap_unit, "--out",
                            str(Path(tmp) / "eval_boot")], Path(tmp) / "fd_boot.log")
            print(out_b)
            if rc != 0:
                raise SystemExit(rc)
            b_stages = json.loads((Path(tmp) / "eval_boot" / "evaluate.json").read_text())[
                "summary"]["timings_s"]
            print(f"side by side, B = {args.bootstrap} ({args.bootstrap_unit}): without {fd_s:.2f} s wall / {cpu_s:.2f} s "
                  f"CPU / peak RSS {rss_mb:.0f} MB; with {b_s:.2f} s wall / {b_cpu:.2f} s CPU / "
                  f"peak RSS {b_rss:.0f} MB; ratio {b_s / fd_s:.2f}× wall, "
                  f"{b_cpu / cpu_s:.2f}× CPU; stages without {stages0}, with {b_stages}")
            boot = {"resamples": args.bootstrap, "unit": args.bootstrap_unit,
                    "wall_s": round(b_s, 3),
                    "cpu_s": round(b_cpu, 2), "peak_rss_mb": round(b_rss, 1),
                    "ratio_wall": round(b_s / fd_s, 2), "ratio_cpu": round(b_cpu / cpu_s, 2),
                    "stages_s": b_stages}
        stages = json.loads((Path(tmp) / "eval" / "evaluate.json").read_text())["summary"][
            "timings_s"]
        load_avg = os.getloadavg()[0]
        print(f"fd evaluate (subprocess, end to end): {fd_s:.2f} s wall, {cpu_s:.2f} s CPU, "
              f"peak RSS {rss_mb:.0f} MB, load average {load_avg:.2f} on {os.cpu_count()} CPUs")
        print("in-process: " + ", ".join(f"{k} {v:.2f} s" for k, v in stages.items())
              + f"; process start + imports + summary ≈ {fd_s - sum(stages.values()):.2f} s")
    devkit_s = None if args.skip_devkit else devkit_seconds(case)
    print(json.dumps({"fd_s": round(fd_s, 3), "devkit_s": None if devkit_s is None
                      else round(devkit_s, 3),
                      "ratio": None if devkit_s is None else round(devkit_s / fd_s, 2),
                      "fd_peak_rss_mb": round(rss_mb, 1), "fd_cpu_s": round(cpu_s, 2),
                      "fd_stages_s": stages, "load_avg_1m": round(load_avg, 2),
                      "bootstrap": boot}))


if __name__ == "__main__":
    main()
