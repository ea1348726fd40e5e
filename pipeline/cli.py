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
from pipeline.cli_prepare import prepare_command  # noqa: E402

app.command("prepare", help="nuScenes (real or simulated) → Parquet tables with motion subclasses.")(prepare_command)
# [synth-commands]
# [evaluate-commands]
# [benchmark-commands]
# [model-commands]


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point."""
    try:
        app(args=argv, standalone_mode=True)
    except FdInputError as exc:
        print(f"fd: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
