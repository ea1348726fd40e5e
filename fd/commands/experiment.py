"""`fd experiment run` and `fd experiment status`: a declared grid of runs and decodings
(`fd.experiment`), trained, inferred, evaluated once and reported; resumable."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer
from rich.console import Console

from fd.experiment import ExperimentSpec, experiment_status, load_experiment, run_experiment
from fd.options import output
from fd.terminal import console as make_console
from fd.terminal import print_table
from pipeline.errors import FdInputError
from pipeline.workspace import OutputKind

app = typer.Typer(help="A TOML grid of training runs and decodings → one evaluation and "
                       "E/report.md (resumable).", invoke_without_command=True,
                  add_completion=False)
_console = Console(stderr=True)


@app.callback()
def _group(ctx: typer.Context) -> None:
    """A TOML grid of training runs and decodings → one evaluation and E/report.md."""
    if ctx.invoked_subcommand is None:  # `fd experiment` alone: the help is the answer
        typer.echo(ctx.get_help())


class Executor(str, Enum):
    LOCAL = "local"
    SLURM = "slurm"


_SLURM_HELP = "Slurm (over the TOML's executor.slurm table): "


@app.command("run")
def run_command(
    file: Path = typer.Argument(..., help="Experiment TOML (experiments/*.toml)."),
    data: Path = typer.Option(..., "--data", help="Prepared workspace W."),
    out: Path = typer.Option(..., "--out", help="Experiment folder E (runs, tables, report)."),
    only: list[str] | None = typer.Option(None, "--only",
                                          help="Only this variant (and what it reads); "
                                               "repeatable."),
    max_steps: int | None = typer.Option(None, "--max-steps", min=1, max=10**9,
                                         help="Smoke run: every run stops at this many "
                                              "optimizer steps."),
    stage: list[str] | None = typer.Option(None, "--stage",
                                           help="Run exactly this planned stage (train-V, "
                                                "infer-V, baselines-V, track-V, evaluate, "
                                                "report); its needs must be done; repeatable."),
    executor: Executor = typer.Option(Executor.LOCAL, "--executor",
                                      help="local: on this machine (--jobs at once); slurm: "
                                           "one sbatch job per stage, then exit "
                                           "(docs/cluster.md)."),
    jobs: int | None = typer.Option(None, "--jobs",
                                    help="--executor local: up to N stages at once as "
                                         "subprocesses (default 1: one process, in order)."),
    partition: str | None = typer.Option(None, "--partition", help=_SLURM_HELP + "partition."),
    account: str | None = typer.Option(None, "--account", help=_SLURM_HELP + "account."),
    gpus: int | None = typer.Option(None, "--gpus",
                                    help=_SLURM_HELP + "GPUs of a training job (torchrun "
                                                       "when > 1)."),
    cpus: int | None = typer.Option(None, "--cpus", help=_SLURM_HELP + "CPUs per job."),
    mem: str | None = typer.Option(None, "--mem", help=_SLURM_HELP + "memory (8G, 500M)."),
    time_limit: str | None = typer.Option(None, "--time",
                                          help=_SLURM_HELP + "time limit ([D-]HH:MM:SS)."),
    sbatch: list[str] | None = typer.Option(None, "--sbatch",
                                            help=_SLURM_HELP + "one more sbatch option "
                                                               "(--qos=high); repeatable."),
) -> None:
    """Train what is missing, infer, evaluate everything (K = 1, 5), write E/report.md.
    Rerun after an interrupt: it continues; a complete grid reruns as a no-op."""
    spec = load_experiment(file)
    options = {"partition": partition, "account": account, "gpus": gpus, "cpus": cpus,
               "mem": mem, "time": time_limit, "extra": tuple(sbatch or ())}
    given = [k for k, v in options.items() if v not in (None, ())]
    if executor is Executor.LOCAL and given:
        raise FdInputError(f"--{'sbatch' if given[0] == 'extra' else given[0]} is for "
                           "--executor slurm")
    if executor is Executor.SLURM and jobs is not None:
        raise FdInputError("--jobs is for --executor local (on Slurm every job runs as soon "
                           "as the cluster allows)")
    if stage and (jobs is not None or executor is Executor.SLURM):
        raise FdInputError("--stage runs its stage here, in this process: no --executor slurm "
                           "or --jobs with it")
    output(out, OutputKind.FOLDER)
    if executor is Executor.SLURM or (jobs is not None and jobs != 1):
        _run_on_executor(spec, file, data, out, executor, jobs, options, tuple(only or ()),
                         max_steps)
        return
    r = run_experiment(spec, data, out, only=tuple(only or ()), stages=tuple(stage or ()),
                       max_steps=max_steps, echo=lambda m: _console.print(m, markup=False, highlight=False))
    if not r.stages_run:
        _console.print("nothing to do: " + ("the stage is done" if stage else
                                            "the grid is complete"))
    if r.report is not None:
        _console.print(f"[green]report[/green] {r.report}")


def _echo(m: str) -> None:
    _console.print(m, markup=False, highlight=False, soft_wrap=True)


def _run_on_executor(spec: ExperimentSpec, file: Path, data: Path, out: Path, executor: Executor,
                     jobs: int | None, options: dict, only: tuple[str, ...],
                     max_steps: int | None) -> None:
    """`--jobs N` (N ≠ 1) or `--executor slurm`: the stages as jobs (fd.executors.grid)."""
    from fd.executors.grid import run_local_grid, submit_grid

    if executor is Executor.LOCAL:
        r = run_local_grid(spec, file, data, out, jobs=jobs, only=only, max_steps=max_steps,
                           echo=_echo)
        _echo(f"{len(r.states)} stage(s) done in {r.wall_s:.1f} s")
        if (out / "report.md").is_file():
            _console.print(f"[green]report[/green] {out / 'report.md'}")
        return
    sub = submit_grid(spec, file, data, out, options=options, only=only,
                      max_steps=max_steps, echo=_echo)
    if not sub.submitted and not sub.queued:
        _console.print("nothing to do: the grid is complete")
        return
    _echo(f"{len(sub.submitted)} job(s) submitted, {len(sub.queued)} already queued; "
          f"follow them: fd experiment status {file} --out {out}")


@app.command("status")
def status_command(
    file: Path = typer.Argument(..., help="Experiment TOML."),
    out: Path = typer.Option(..., "--out", help="Experiment folder E."),
) -> None:
    """Per variant: trained (steps / planned), inferred, evaluated; per stage, where E holds
    Slurm jobs: the job id and its state. Writes nothing."""
    spec = load_experiment(file)
    if not Path(out).is_dir():  # a typo would list "no" everywhere and exit 0
        raise FdInputError(f"experiment folder not found: {out} (`fd experiment run {file} "
                           f"--data W --out {out}` makes it)")
    rows = experiment_status(spec, out)
    cols = ("variant", "role", "model", "trained", "inferred", "evaluated")
    console = make_console()
    print_table(console, f"fd experiment status — {out}", cols,
                [[r[c] for c in cols] for r in rows])
    from fd.executors.grid import grid_jobs_status

    jobs = grid_jobs_status(spec, out)
    if jobs is not None:
        print_table(console, f"Slurm jobs — {Path(out) / 'slurm'}", ("stage", "job", "state", "slurm"),
                    [[j.name, j.job_id or "", j.state, j.slurm or ""] for j in jobs])
