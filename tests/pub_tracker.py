"""CenterPoint's PubTracker loop as published (tianweiy/CenterPoint,
tools/nusc_tracking/pub_tracker.py), one detection at a time: the reference that
tests/test_tracking.py checks `fd track --rule centerpoint` against and benchmarks/track.py
times beside it (`python -m benchmarks.track` imports it as `tests.pub_tracker`)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def pub_tracker(det: pa.Table, samples: pa.Table, gate: dict, max_age: int = 3) -> dict:
    """PubTracker's rules (the detector's order: score descending, then detection_id; float32
    distances; coasting by the displacement stored at the last match; an empty keyframe drops
    every track; a new scene starts afresh): (sample_token, detection_id) → track number in order
    of creation. `gate`: class → m."""
    rows = det.to_pylist()
    by_tok: dict[str, list] = {}
    for r in rows:
        by_tok.setdefault(r["sample_token"], []).append(r)
    order = sorted(samples.to_pylist(), key=lambda s: (s.get("scene_name") or "", s["frame_idx"]))
    out, next_id, tracks, scene, last_t = {}, 0, [], object(), 0
    for s in order:
        if s.get("scene_name") != scene:
            scene, tracks = s.get("scene_name"), []
            last_t = s["timestamp_us"]
        lag = (s["timestamp_us"] - last_t) / 1e6
        last_t = s["timestamp_us"]
        dets = sorted(by_tok.get(s["sample_token"], []),
                      key=lambda r: (-r["score"], r["detection_id"]))
        if not dets:
            tracks = []
            continue
        used, matched, new = set(), [], []
        for r in dets:
            cx = np.float32(r["x_m"] + np.float32(-r["vx_mps"] * lag))
            cy = np.float32(r["y_m"] + np.float32(-r["vy_mps"] * lag))
            best, best_d = None, np.float32(np.inf)
            for j, t in enumerate(tracks):
                if j in used or t["cls"] != r["class"]:
                    continue
                d = np.sqrt((np.float32(t["x"]) - cx) ** 2 + (np.float32(t["y"]) - cy) ** 2)
                if d <= np.float32(gate[r["class"]]) and d < best_d:
                    best, best_d = j, d
            item = {"cls": r["class"], "x": r["x_m"], "y": r["y_m"], "age": 1,
                    "ox": r["vx_mps"] * lag, "oy": r["vy_mps"] * lag}
            if best is None:
                new.append((r, item))
            else:
                used.add(best)
                item["id"] = tracks[best]["id"]
                matched.append(item)
                out[(r["sample_token"], r["detection_id"])] = item["id"]
        for r, item in new:
            item["id"], next_id = next_id, next_id + 1
            out[(r["sample_token"], r["detection_id"])] = item["id"]
        coast = [{**t, "x": t["x"] + t["ox"], "y": t["y"] + t["oy"], "age": t["age"] + 1}
                 for j, t in enumerate(tracks) if j not in used and t["age"] < max_age]
        tracks = matched + [item for _, item in new] + coast
    return out
