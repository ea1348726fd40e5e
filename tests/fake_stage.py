"""A stand-in stage for the executor tests, run as `python -m fake_stage …` with tests/ on
PYTHONPATH: reads its inputs, optionally waits or fails, writes its one output atomically.

    python -m fake_stage --out B --text b --read A [--sleep 1] [--fail] [--started M]

B holds one JSON object: text, the texts of what it read, OMP_NUM_THREADS,
CUDA_VISIBLE_DEVICES and the start / end times (monotonic clock, s)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--text", required=True)
    p.add_argument("--read", action="append", default=[])
    p.add_argument("--sleep", type=float, default=0.0)
    p.add_argument("--fail", action="store_true")
    p.add_argument("--started")
    a = p.parse_args(argv)
    start = time.time()
    if a.started:
        Path(a.started).write_text(str(os.getpid()))
    inputs = []
    for r in a.read:
        if not Path(r).is_file():
            print(f"fake_stage: input {r} missing", file=sys.stderr)
            return 3
        inputs.append(json.loads(Path(r).read_text())["text"])
    time.sleep(a.sleep)
    if a.fail:
        print("fake_stage: failing as asked", file=sys.stderr)
        return 1
    rec = {"text": a.text, "read": inputs, "omp": os.environ.get("OMP_NUM_THREADS"),
           "cuda": os.environ.get("CUDA_VISIBLE_DEVICES"), "start": start, "end": time.time()}
    tmp = Path(a.out + ".tmp")
    tmp.write_text(json.dumps(rec))
    tmp.replace(a.out)
    print(f"fake_stage: wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
