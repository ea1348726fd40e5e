"""The job graph an executor runs: one `Job` per stage (its fd command, the stages it needs),
checked and put in dependency order, and the command line that runs a job's fd command
(`Launcher`: `python -m fd.cli …`, or under `torchrun` for a multi-GPU training)."""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import FdInputError

JOB_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}$")  # a file name and a Slurm job name


@dataclass(frozen=True)
class Job:
    """One stage as a job. `argv`: the arguments of the one fd command it runs (after `fd`);
    `needs`: the jobs whose outputs it reads; `done`: nothing to run; `kind`: train / infer /
    baselines / track / evaluate / report (a train job asking for G > 1 GPUs runs under
    torchrun); `family`: the model family whose resources it takes (None: the defaults)."""

    name: str
    argv: tuple[str, ...]
    needs: tuple[str, ...] = ()
    done: bool = False
    kind: str = ""
    family: str | None = None


def check_graph(jobs: Sequence[Job]) -> tuple[Job, ...]:
    """`jobs` in dependency order (each after the jobs it needs; otherwise as given). Raises
    FdInputError for a bad or repeated name, a need that is no job, or a cycle."""
    by_name: dict[str, Job] = {}
    for j in jobs:
        if not JOB_NAME.match(j.name):
            raise FdInputError(f"job {j.name!r}: use 1 … 100 letters, digits, _ . + and -")
        if j.name in by_name:
            raise FdInputError(f"two jobs named {j.name!r}")
        if not j.argv:
            raise FdInputError(f"job {j.name}: no command")
        by_name[j.name] = j
    for j in jobs:
        for n in j.needs:
            if n not in by_name:
                raise FdInputError(f"job {j.name} needs {n!r}, which is no job of the graph")
    out: list[Job] = []
    placed: set[str] = set()
    visiting: set[str] = set()

    def visit(j: Job) -> None:
        if j.name in placed:
            return
        if j.name in visiting:
            raise FdInputError(f"the job graph has a cycle through {j.name}")
        visiting.add(j.name)
        for n in j.needs:
            visit(by_name[n])
        visiting.discard(j.name)
        placed.add(j.name)
        out.append(j)

    for j in jobs:
        visit(j)
    return tuple(out)


def blocked_by(jobs: Sequence[Job], failed: set[str]) -> set[str]:
    """The names of the jobs that need a job of `failed`, directly or through others."""
    out: set[str] = set()
    for j in check_graph(jobs):  # dependency order: a job's needs are decided before it
        if any(n in failed or n in out for n in j.needs):
            out.add(j.name)
    return out


@dataclass(frozen=True)
class Launcher:
    """How a job's fd arguments become a command line: `python -m module ARGS`, or
    `torchrun --standalone --nproc-per-node=G -m module ARGS` for G > 1 processes."""

    python: str = sys.executable
    module: str = "fd.cli"

    def argv(self, args: Sequence[str], nproc: int = 1) -> list[str]:
        if nproc <= 1:
            return [self.python, "-m", self.module, *args]
        torchrun = Path(self.python).parent / "torchrun"
        head = [str(torchrun)] if torchrun.is_file() else \
            [self.python, "-m", "torch.distributed.run"]
        return [*head, "--standalone", f"--nproc-per-node={nproc}", "-m", self.module, *args]


DEFAULT_LAUNCHER = Launcher()
