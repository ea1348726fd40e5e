"""`fd experiment run` and `fd experiment status`: a declared grid of runs and decodings
(`fd.experiment`), trained, inferred, evaluated once and reported; resumable."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from fd.experiment import experiment_status, load_experiment, run_experiment
from fd.options import output
from pipeline.workspace import OutputKind

app = typer.Typer(help="A TOML grid of training runs and decodings → one evaluation and "
                       "E/report.md (resumable).", invoke_without_command=True)
_console = Console(stderr=True)


@app.callback()
def _group(ctx: typer.Context) -> None:
    """A TOML grid of training runs and decodings → one evaluation and E/report.md."""
    if ctx.invoked_subcommand is None:  # `fd experiment` alone: the help is the answer
        typer.echo(ctx.get_help())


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
) -> None:
    """Train what is missing, infer, evaluate everything (K = 1, 5), write E/report.md.
    Rerun after an interrupt: it continues; a complete grid reruns as a no-op."""
    spec = load_experiment(file)
    output(out, OutputKind.FOLDER)
    r = run_experiment(spec, data, out, only=tuple(only or ()), stages=tuple(stage or ()),
                       max_steps=max_steps, echo=lambda m: _console.print(m, markup=False, highlight=False))
    if not r.stages_run:
        _console.print("nothing to do: " + ("the stage is done" if stage else
                                            "the grid is complete"))
    if r.report is not None:
        _console.print(f"[green]report[/green] {r.report}")


@app.command("status")
def status_command(
    file: Path = typer.Argument(..., help="Experiment TOML."),
    out: Path = typer.Option(..., "--out", help="Experiment folder E."),
) -> None:
    """Per variant: trained (steps / planned), inferred, evaluated. Writes nothing."""
    rows = experiment_status(load_experiment(file), out)
    t = Table(title=f"fd experiment status — {out}")
    for c in ("variant", "role", "model", "trained", "inferred", "evaluated"):
        t.add_column(c)
    for r in rows:
        t.add_row(*(r[c] for c in ("variant", "role", "model", "trained", "inferred",
                                   "evaluated")))
    Console().print(t)
