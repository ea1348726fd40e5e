"""The `fd` command line: a thin typer layer over the pipeline functions.

Every command raises `FdInputError` for bad input; `main` turns it into one line on stderr and
exit code 2.
"""

from __future__ import annotations

import sys

import typer

from pipeline import __version__
from pipeline.errors import FdInputError

app = typer.Typer(
    name="fd",
    help="End-to-end LiDAR detection and forecasting benchmark (FutureDet, CVPR 2022).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fd {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """End-to-end LiDAR detection and forecasting benchmark (FutureDet, CVPR 2022)."""


# Each area registers its commands here, one line per command, in fd's workflow order.
from pipeline.cli_demo import demo_command  # noqa: E402

app.command("demo", help="Main job: synth → prepare → simulated detector → baselines → evaluate → report.")(demo_command)
from pipeline.cli_prepare import prepare_command  # noqa: E402

app.command("prepare", help="nuScenes (real or simulated) → Parquet tables with motion subclasses.")(prepare_command)
from pipeline.cli_synth import synth_command  # noqa: E402

app.command("synth", help="Write a simulated nuScenes-format LiDAR world (the embedded default dataset).")(synth_command)
from pipeline.cli_evaluate import evaluate_command, export_command, import_command  # noqa: E402

app.command("import", help="nuScenes submission JSON / FutureDet result JSON → prediction table.")(import_command)
app.command("evaluate", help="Forecasting AP and friends → metrics + per-match tables.")(evaluate_command)
app.command("export", help="Prediction table → nuScenes detection submission JSON.")(export_command)
from pipeline.cli_benchmark import (  # noqa: E402
    detect_command, query_command, report_command, run_baselines_command)

app.command("detect", help="Detections table; --simulated: noisy ground truth (seeded).")(detect_command)
app.command("run-baselines", help="cp / cp-static / cv forecasts from a detections table.")(run_baselines_command)
app.command("report", help="Paper tables (DuckDB SQL over metrics) and PR / BEV plots.")(report_command)
app.command("query", help="Read-only SQL over every table of a workspace.")(query_command)
from pipeline.cli_model import infer_command, train_command  # noqa: E402

app.command("train", help="Train a detector / FutureDet / FaF* model (resumable).")(train_command)
app.command("infer", help="Run a trained model → detections (detector) or predictions (FutureDet, FaF*).")(infer_command)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point."""
    try:
        app(args=argv, standalone_mode=True)
    except FdInputError as exc:
        print(f"fd: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
