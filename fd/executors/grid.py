"""`fd experiment run --executor local --jobs N | --executor slurm` and the job table of
`fd experiment status`: an experiment's planned stages (`fd.experiment.prepare_grid`) run as
a job graph, each job one `fd experiment run … --stage NAME` (fd.executors.stages)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import tomllib

from fd.executors import local, slurm
from fd.executors.graph import DEFAULT_LAUNCHER, Job, Launcher
from fd.executors.resources import SlurmSpec, parse_executor_table, with_options
from fd.executors.stages import stage_jobs
from pipeline.errors import FdInputError

Echo = Callable[[str], None]


def slurm_table(text: str, where: str) -> SlurmSpec:
    """The `[executor.slurm]` table of an experiment TOML's `text` (absent: the defaults;
    `fd.experiment.parse_experiment` has checked it)."""
    return parse_executor_table(tomllib.loads(text).get("executor", {}), where)


def _jobs(spec: Any, file: Path, data: Path, out: Path, only: Sequence[str],
          max_steps: int | None) -> tuple[Job, ...]:
    """Record the grid in E (as the planning run does) and return its stages as jobs."""
    from fd.experiment import prepare_grid

    stages = prepare_grid(spec, data, out, only=only, max_steps=max_steps)
    return stage_jobs(stages, file, data, out, max_steps, only)


def run_local_grid(spec: Any, file: Path, data: Path, out: Path, *, jobs: int,
                   only: Sequence[str] = (), max_steps: int | None = None,
                   launcher: Launcher = DEFAULT_LAUNCHER, echo: Echo = print
                   ) -> local.LocalResult:
    """Every not-done stage, up to `jobs` at once (fd.executors.local). A failed stage: its
    log's last line and path said; FdInputError naming them once the others finished."""
    local.check_jobs(jobs)
    graph = _jobs(spec, file, data, out, only, max_steps)
    todo = [j for j in graph if not j.done]
    echo(f"{len(todo)} stage(s) to run, up to {jobs} at once"
         + (f" (logs: {Path(out) / local.FOLDER / 'logs'})" if todo else ""))
    r = local.run_local(graph, jobs, out, launcher=launcher, echo=echo)
    if r.failed:
        skipped = sum(s == "skipped" for s in r.states.values())
        raise FdInputError(f"stage(s) failed: {', '.join(r.failed)} (logs in "
                           f"{Path(out) / local.FOLDER / 'logs'}; {skipped} stage(s) after "
                           "them not run; rerun to retry)")
    return r


def submit_grid(spec: Any, file: Path, data: Path, out: Path, *, options: dict[str, Any],
                only: Sequence[str] = (), max_steps: int | None = None,
                launcher: Launcher = DEFAULT_LAUNCHER, echo: Echo = print) -> slurm.Submitted:
    """Submit every stage neither done nor queued (fd.executors.slurm), resources from the
    TOML's [executor.slurm] and `options`. Bad resources, no sbatch, a request Slurm refuses:
    FdInputError before anything is written or submitted."""
    res = with_options(slurm_table(spec.text, Path(spec.path).name), **options)
    slurm.check_tools()
    out = Path(out)
    from fd.experiment import plan

    def graph() -> tuple[Job, ...]:  # planned from E's records as they are now
        return stage_jobs(plan(spec, data, out, only=only, max_steps=max_steps), file, data,
                          out, max_steps, only)

    slurm.check_requests(graph, res, out, title=spec.name, launcher=launcher)
    _jobs(spec, file, data, out, only, max_steps)  # records the grid in E
    return slurm.submit(graph, res, out, title=spec.name, launcher=launcher, echo=echo)


def grid_jobs_status(spec: Any, out: Path) -> list[slurm.JobStatus] | None:
    """Each stage's Slurm job and state when E holds submitted jobs, else None."""
    out = Path(out)
    if not (out / slurm.FOLDER / slurm.RECORD).is_file():
        return None
    from fd.experiment import plan
    from pipeline.io import read_json

    record = read_json(out / "experiment.json", "experiment record")
    data = Path(record.get("data", ".")) if isinstance(record, dict) else Path(".")
    max_steps = record.get("max_steps") if isinstance(record, dict) else None
    return slurm.status(lambda: stage_jobs(plan(spec, data, out, max_steps=max_steps),
                                           Path(spec.path), data, out, max_steps), out)
