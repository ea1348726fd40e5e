"""`fd report` and `fd query`: DuckDB SQL over the workspace tables."""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from fd import terminal
from fd.options import output
from pipeline.errors import FdInputError
from pipeline.evaluate.config import MAX_K
from pipeline.io import write_bytes_atomic
from pipeline.workspace import OutputKind
from reports.plots import PlotKind, plot_bev, plot_pr
from reports.query import OutputFormat, query_workspace
from reports.render import ReportFormat, ReportTable, report_table

_console = terminal.console(stderr=True)


def report_command(
    table: ReportTable = typer.Option(None, "--table", help="Report table."),  # noqa: B008
    plot: PlotKind = typer.Option(None, "--plot", help="Plot instead of a table."),  # noqa: B008
    eval_dir: Path = typer.Option(None, "--eval", help="Evaluation folder E (metrics.parquet)."),
    workspace: Path = typer.Option(None, "--workspace", help="Workspace W (reads W/eval/)."),
    fmt: ReportFormat = typer.Option(ReportFormat.MARKDOWN, "--format", help="Table format."),  # noqa: B008
    out: Path = typer.Option(None, "--out", help="Write here instead of stdout (PNG for plots)."),
    k: int = typer.Option(1, "--k", min=1, max=MAX_K,
                          help="Top-K of the forecasts (as evaluated: 1 or 5)."),
    cls: str = typer.Option("car", "--class", help="Object class."),
    sample: str = typer.Option(None, "--sample", help="bev: the sample token to draw."),
    method: str = typer.Option(None, "--method", help="Plots: method(s), comma-separated."),
    threshold: float = typer.Option(None, "--threshold", min=0.0, max=100.0,
                                    help="pr: one current-frame threshold (m) [average of all]."),
    min_score: float = typer.Option(0.3, "--min-score", min=0.0, max=1.0,
                                    help="bev: draw detections scoring at least this."),
    base: str = typer.Option(None, "--base",
                             help="ablation: the base method [the methods row with role base]."),
    ci: bool = typer.Option(False, "--ci",
                            help="results, breakdown: each value with its 95 % interval [low, high] "
                                 "(`fd evaluate --bootstrap B`)."),
    seeds: bool = typer.Option(False, "--seeds",
                               help="results, ablation: one row per group of training seeds "
                                    "(fd experiment's seeds): mean ± sd and the two-level "
                                    "95 % interval."),
) -> None:
    """Paper-style tables (DuckDB SQL over `metrics`) and plots (PR curves, bird's-eye view)."""
    if (table is None) == (plot is None):
        raise FdInputError("give exactly one of --table breakdown|results|ablation or "
                           "--plot pr|bev")
    output(out, OutputKind.FILE)
    if table is not None:
        text = report_table(table, eval_dir=eval_dir, workspace=workspace, fmt=fmt, k=k, cls=cls,
                            base=base, ci=ci, seeds=seeds)
        if out is None:
            sys.stdout.write(text)
        else:
            write_bytes_atomic(text.encode(), out)
            _console.print(f"[green]wrote[/green] {out}")
        return
    methods = [m.strip() for m in method.split(",") if m.strip()] if method else None
    if plot is PlotKind.PR:
        path = plot_pr(eval_dir=eval_dir, workspace=workspace, cls=cls, k=k, methods=methods,
                       threshold_m=threshold, out=out)
    else:
        if sample is None or workspace is None:
            raise FdInputError("--plot bev needs --workspace W and --sample TOKEN")
        path = plot_bev(workspace, sample, methods=methods, min_score=min_score, out=out)
    _console.print(f"[green]wrote[/green] {path}")


def query_command(
    sql: str = typer.Argument(..., help="One SELECT / WITH query."),
    workspace: Path = typer.Option(Path("."), "--workspace", "-w", help="Workspace folder W."),
    fmt: OutputFormat = typer.Option(OutputFormat.MARKDOWN, "--format", help="Output format."),  # noqa: B008
) -> None:
    """Read-only DuckDB SQL over every table of a workspace (views by table name).

    Values come as stored: `metrics.value` is a fraction (AP 0.412), where `fd report` and
    `fd evaluate` print percent (41.2); distances are metres."""
    sys.stdout.write(query_workspace(workspace, sql, fmt))
