"""Speed of `fd prepare`'s table building at nuScenes-trainval scale.

Tiles the real scene's metadata (../shared/nuscenes-real) into N scenes with fresh tokens
(metadata only; keyframe files are shared through a symlinked samples/ folder, sweep files are
absent as in the real scene, so it runs with --allow-missing-sweeps), loads it with the devkit
(not timed), then times `pipeline.prepare` (table building, file checks, per-scene writes, final
check) and, side by side, a per-annotation devkit loop computing the same forecast ground truth
(box_velocity, next-chain walk, subclass) on a subset, and prints samples per second for both.

    python benchmarks/prepare.py [--scenes 850] [--naive-scenes 10]
Last line: {"scenes":…, "samples":…, "fd_s":…, "fd_samples_per_s":…, "naive_samples_per_s":…, "ratio":…}
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
import time
from pathlib import Path

PER_COPY = ("scene", "sample", "sample_data", "sample_annotation", "instance", "ego_pose")
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")
REAL = Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real"


def tile(src: Path, dst: Path, copies: int, version: str = "v1.0-bench") -> None:
    tables = {t: json.loads((src / "v1.0-mini" / f"{t}.json").read_text()) for t in TABLES}
    local = {r["token"] for t in PER_COPY for r in tables[t]}
    (dst / version).mkdir(parents=True)
    (dst / "samples").symlink_to(src / "samples")
    (dst / "maps").symlink_to(src / "maps")

    def fresh(tok: str, i: int) -> str:
        return hashlib.md5(f"{i}:{tok}".encode()).hexdigest() if tok in local else tok

    def remap(rec: dict, i: int) -> dict:
        out = {}
        for k, v in rec.items():
            if isinstance(v, str):
                out[k] = fresh(v, i)
            elif isinstance(v, list) and v and isinstance(v[0], str):
                out[k] = [fresh(x, i) for x in v]
            else:
                out[k] = v
        return out

    for t in TABLES:
        recs = tables[t]
        if t in PER_COPY:
            recs = [remap(r, i) for i in range(copies) for r in recs]
            if t == "scene":
                for i, r in enumerate(recs):
                    r["name"] = f"scene-{i:04d}"
        (dst / version / f"{t}.json").write_text(json.dumps(recs))


def naive_rate(nusc, n_scenes: int) -> tuple[int, float]:
    """The same ground truth through per-annotation devkit calls (the usual script style)."""
    import numpy as np
    from pyquaternion import Quaternion
    from shapely.geometry import Polygon

    def poly(xy, wl, yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        return Polygon([(xy[0] + a * c - b * s, xy[1] + a * s + b * c) for a, b in
                        ((wl[1] / 2, wl[0] / 2), (-wl[1] / 2, wl[0] / 2),
                         (-wl[1] / 2, -wl[0] / 2), (wl[1] / 2, -wl[0] / 2))])

    t0, n = time.perf_counter(), 0
    for scene in nusc.scene[:n_scenes]:
        tok = scene["first_sample_token"]
        while tok:
            sample = nusc.get("sample", tok)
            n += 1
            for at in sample["anns"]:
                ann = nusc.get("sample_annotation", at)
                if not ann["category_name"].startswith(("vehicle.car", "human.pedestrian")):
                    continue
                chain = [ann]
                while len(chain) < 7 and chain[-1]["next"]:
                    chain.append(nusc.get("sample_annotation", chain[-1]["next"]))
                vels = [nusc.box_velocity(a["token"]) for a in chain]
                if len(chain) == 7:
                    a0, a6 = chain[0], chain[-1]
                    y0 = Quaternion(a0["rotation"]).yaw_pitch_roll[0]
                    y6 = Quaternion(a6["rotation"]).yaw_pitch_roll[0]
                    p0, p6 = poly(a0["translation"], a0["size"], y0), poly(a6["translation"], a6["size"], y6)
                    v = np.nan_to_num(vels[0])
                    shifted = poly(np.array(a0["translation"][:2]) + v[:2] * 3.0, a0["size"], y0)
                    _ = p0.intersection(p6).area > 0 or shifted.intersection(p6).area > 0
            tok = sample["next"]
    return n, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=850)
    ap.add_argument("--naive-scenes", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from nuscenes.nuscenes import NuScenes

    from pipeline.prepare import prepare_workspace

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "root"
        t0 = time.perf_counter()
        tile(REAL, root, args.scenes)
        print(f"tiled {args.scenes} scenes in {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        nusc = NuScenes("v1.0-bench", str(root), verbose=False)
        print(f"devkit load {time.perf_counter() - t0:.1f} s (not counted)")
        t0 = time.perf_counter()
        res = prepare_workspace(root, "v1.0-bench", Path(tmp) / "ws", nsweeps=10, allow_missing_sweeps=True,
                      workers=args.workers, nusc=nusc, progress=False)
        fd_s = time.perf_counter() - t0
        samples = res.counts["samples"]
        print(f"fd prepare: {samples} samples, {res.counts['gt_tracks']} tracks, "
              f"{res.counts['gt_boxes']} boxes in {fd_s:.1f} s ({samples / fd_s:.0f} samples/s)")
        n, naive_s = naive_rate(nusc, args.naive_scenes)
        print(f"naive devkit loop: {n} samples in {naive_s:.1f} s ({n / naive_s:.0f} samples/s)")
        print(json.dumps({"scenes": args.scenes, "samples": samples, "fd_s": round(fd_s, 2),
                          "fd_samples_per_s": round(samples / fd_s, 1),
                          "naive_samples_per_s": round(n / naive_s, 1),
                          "ratio": round((samples / fd_s) / (n / naive_s), 2)}))


if __name__ == "__main__":
    main()
