"""Trajectron inference throughput on tracks at (scaled) nuScenes-val size beside a reference:
the same model run agent by agent (batch of one), on a subset, with the same outputs.

    python -m benchmarks.trajectron [--scenes 150] [--frames 40] [--per-frame 100]
        [--k 5] [--run RUN] [--reference 200] [--threads 2]

150 × 40 × 100 = 600,000 agents ≈ nuScenes val (6,019 keyframes × 100 detections); the default
is a 1/5 scale sample (30 scenes). Tracks come from `fd track` on `benchmarks.track.make_case`.
Prints agents/s of the history builder, the network and the PREDICTIONS table, end to end, of
the reference, and their ratio; checks the reference's forecasts equal the batched ones.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from baselines.tracking import TrackerConfig, track
from benchmarks.track import make_case
from trajectron.config import make_config
from trajectron.history import track_agents
from trajectron.infer import forecast_agents, load_run, predictions_table
from trajectron.model import Trajectron


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--per-frame", type=int, default=100)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--run", default=None, help="a trained run (default: untrained weights)")
    ap.add_argument("--reference", type=int, default=200, help="agents run one by one")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=8192)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    det, samples = make_case(args.scenes, args.frames, args.per_frame)
    tracks, _ = track(det, samples, TrackerConfig())
    n = tracks.num_rows
    if args.run:
        _, model = load_run(args.run, torch.device("cpu"))
    else:
        torch.manual_seed(0)
        model = Trajectron(make_config()).eval()

    t0, c0 = time.perf_counter(), time.process_time()
    agents = track_agents(samples, tracks)
    t1, c1 = time.perf_counter(), time.process_time()
    fc = forecast_agents(model, agents, args.k, batch_size=args.batch_size)
    t2, c2 = time.perf_counter(), time.process_time()
    table = predictions_table(tracks, fc, "bench+trajectron")
    t3, c3 = time.perf_counter(), time.process_time()
    print(f"agents {n:,} (K = {args.k}, {table.num_rows:,} prediction rows), "
          f"{args.threads} thread(s); wall time, and CPU time of this process (all threads)")
    for what, s, c in (("history + neighbours", t1 - t0, c1 - c0), ("network", t2 - t1, c2 - c1),
                       ("predictions table", t3 - t2, c3 - c2), ("end to end", t3 - t0, c3 - c0)):
        print(f"  {what:22s} {s:7.2f} s wall {n / s:10,.0f} agents/s | {c:7.2f} s CPU "
              f"{n / c:10,.0f} agents/CPU-s")

    m = min(args.reference, n)
    sub = agents.take(np.arange(m))
    r0 = time.perf_counter()
    ref = forecast_agents(model, sub, args.k, batch_size=1)
    r1 = time.perf_counter()
    ref_rate = m / (r1 - r0)
    print(f"reference (network, one agent at a time, {m} agents): {ref_rate:,.0f} agents/s; "
          f"batched network / reference = {n / (t2 - t1) / ref_rate:.1f}×, "
          f"end to end / reference = {n / (t3 - t0) / ref_rate:.1f}×")
    for key in ("x", "y", "yaw", "prob"):
        err = np.abs(ref[key] - fc[key][:m]).max()
        assert err < 1e-3, f"{key}: reference differs by {err}"
    print("reference forecasts equal the batched ones (|Δ| < 1e-3)")


if __name__ == "__main__":
    main()
