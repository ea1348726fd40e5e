"""Start-up of an fd process: `fd COMMAND --help` in fresh interpreters, fd's CLI (which
imports only the command's own module) beside the same command after importing all seven
command modules first (what every fd process did before the CLI loaded them lazily).

    python -m benchmarks.startup [--command query] [--repeat 7]

Run from the repository root. Prints the median wall and CPU seconds of each and their ratio;
`python -c pass` is the interpreter's own floor.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time

ALL = ("fd.commands.data", "fd.commands.demo", "fd.commands.detections",
       "fd.commands.experiment", "fd.commands.models", "fd.commands.results",
       "fd.commands.scoring")


def _run(code: str, argv: list[str]) -> tuple[float, float]:
    """(wall, CPU) seconds of `python -c code ARGV` (its output discarded)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, *argv], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, env=dict(os.environ))
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--command", default="query")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    cli = "import sys; from fd.cli import main; main(sys.argv[1:])"
    cases = {"python -c pass": ("pass", []),
             f"fd {args.command} --help (lazy)": (cli, [args.command, "--help"]),
             f"fd {args.command} --help, all command modules imported first":
                 (f"import {', '.join(ALL)}; " + cli, [args.command, "--help"])}
    _run(cli, ["--version"])  # warm the page cache
    rows = {}
    for _ in range(args.repeat):  # interleaved, so that drift in the machine's load hits all
        for name, (code, argv) in cases.items():
            rows.setdefault(name, []).append(_run(code, argv))
    print(f"cores available: {len(os.sched_getaffinity(0))}, repeat {args.repeat}, "
          f"1-min load avg {os.getloadavg()[0]:.1f}")
    med = {n: (statistics.median(w for w, _ in r), statistics.median(c for _, c in r))
           for n, r in rows.items()}
    for name, (wall, cpu) in med.items():
        print(f"{wall:6.3f} s wall {cpu:6.3f} s CPU  {name}")
    lazy, eager = list(med.values())[1:]
    print(f"eager / lazy: {eager[0] / lazy[0]:.2f}× wall, {eager[1] / lazy[1]:.2f}× CPU; "
          f"{eager[1] - lazy[1]:.3f} s of CPU less per process")


if __name__ == "__main__":
    main()
