"""The copy-paste database's point selection: `points_in_moving_boxes` (the boxes' reach cells,
then the exact test on the points near them) beside the reference, the exact test of every
box on all of a frame's points, on the train frames of a simulated world; same indices.

    python -m benchmarks.copypaste [--data W] [--scenes 4] [--duration-s 10]

Run from the repository root. Without --data, a world of --scenes × --duration-s is simulated
and prepared in a temporary folder (deleted afterwards). Prints each side's CPU seconds over
the frames (points read beforehand, not timed) and their ratio.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from futuredet.config import Method, make_config
from futuredet.copypaste import points_in_moving_box, points_in_moving_boxes
from futuredet.frames import load_frames, load_points
from pipeline.prepare import prepare_workspace
from pipeline.synth import SynthConfig, synthesize
from pipeline.workspace import Workspace


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--duration-s", type=float, default=10.0)
    args = ap.parse_args()
    tmp = None
    if args.data is None:
        tmp = Path(tempfile.mkdtemp(prefix="fd-copypaste-bench-"))
        cfg = SynthConfig(scenes=args.scenes, duration_s=args.duration_s)
        synthesize(cfg, tmp / "data", workers=2, progress=False)
        prepare_workspace(tmp / "data", cfg.version, tmp / "ws", progress=False)
    ws = args.data or tmp / "ws"
    cfg = make_config(Method.FUTUREDET)
    frames = load_frames(Workspace(ws), cfg, cfg.data.train_split)
    work = [(load_points(f, cfg), f.boxes[:, 0]) for f in frames if len(f.labels)]
    t0 = time.process_time()
    fast = [points_in_moving_boxes(p, b) for p, b in work]
    t1 = time.process_time()
    ref = [[np.flatnonzero(points_in_moving_box(p, box)) for box in b] for p, b in work]
    t2 = time.process_time()
    same = all(len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
               for a, b in zip(fast, ref))
    boxes = sum(len(b) for _, b in work)
    points = sum(len(p) for p, _ in work)
    print(f"{len(work)} frames, {boxes} boxes, {points / len(work):.0f} points a frame "
          f"(nsweeps {cfg.data.nsweeps}); identical indices: {same}")
    print(f"reach cells: {t1 - t0:.3f} s CPU; every box on every point: {t2 - t1:.3f} s CPU; "
          f"ratio {(t2 - t1) / (t1 - t0):.1f}×")
    if tmp is not None:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
