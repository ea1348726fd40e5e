"""An experiment's planned stages (`fd.experiment.plan`) as a job graph: each job runs
`fd experiment run E.toml --data W --out E --stage NAME [--max-steps N]`, its needs the
stage's, its resources those of the stage's model family."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Protocol

from fd.executors.graph import Job


class PlannedLike(Protocol):
    """What a job needs of a planned stage (`fd.experiment.PlannedStage` has it)."""

    name: str
    kind: str
    family: str | None
    needs: tuple[str, ...]
    done: bool


def stage_argv(name: str, toml: Path, data: Path, out: Path, max_steps: int | None,
               only: Sequence[str] = ()) -> tuple[str, ...]:
    """The fd arguments that run stage `name` alone, planned as the submitting run planned
    it (`--only`, `--max-steps`). The TOML's path as given (E's record names it so: a job
    runs in the submitting directory), the folders absolute."""
    argv = ["experiment", "run", str(toml), "--data", str(Path(data).resolve()),
            "--out", str(Path(out).resolve()), "--stage", name]
    argv += [a for v in only for a in ("--only", v)]
    return tuple(argv + (["--max-steps", str(max_steps)] if max_steps is not None else []))


def stage_jobs(stages: Iterable[PlannedLike], toml: Path, data: Path, out: Path,
               max_steps: int | None = None, only: Sequence[str] = ()) -> tuple[Job, ...]:
    """One Job per planned stage, in the plan's order."""
    return tuple(Job(s.name, stage_argv(s.name, toml, data, out, max_steps, only),
                     needs=s.needs, done=s.done, kind=s.kind, family=s.family) for s in stages)
