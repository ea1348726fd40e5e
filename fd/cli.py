"""The `fd` command line: a thin typer layer over the stage and method functions.

Every command raises `FdInputError` for bad input, and click raises a usage error for a bad
option; `main` turns either into one line `fd: error: …` on stderr and exit code 2. A fault
of the system the command runs on (`OSError`: a read-only or full output location, a lost
file; `MemoryError`) is one line `fd: error: …` with exit code 1; Ctrl-C is `fd: interrupted`
with exit code 130. Outputs are written atomically, so a failed command changes no output.
"""

from __future__ import annotations

import errno
import re
import sys

import typer

from fd.commands.data import prepare_command, synth_command
from fd.commands.demo import demo_command
from fd.commands.detections import detect_command, run_baselines_command, track_command
from fd.commands.experiment import app as experiment_app
from fd.commands.models import infer_command, train_command
from fd.commands.results import query_command, report_command
from fd.commands.scoring import (
    evaluate_command,
    evaluate_tracks_command,
    export_command,
    import_command,
)
from fd.options import EXIT_INTERRUPTED, FdGroup
from pipeline import __version__
from pipeline.errors import FdInputError
from pipeline.progress import close_open_bars

app = typer.Typer(
    name="fd",
    cls=FdGroup,
    help="End-to-end LiDAR detection and forecasting benchmark (FutureDet, CVPR 2022).",
    invoke_without_command=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fd {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """End-to-end LiDAR detection and forecasting benchmark (FutureDet, CVPR 2022)."""
    if ctx.invoked_subcommand is None:  # `fd` alone: the help is the answer, not an error
        typer.echo(ctx.get_help())


# In fd's workflow order.
_COMMANDS = [
    ("demo", demo_command,
     "Main job: synth → prepare → simulated detector → baselines → evaluate → report."),
    ("prepare", prepare_command, "nuScenes (real or simulated) → Parquet tables with motion subclasses."),
    ("synth", synth_command, "Write a simulated nuScenes-format LiDAR world (the embedded default dataset)."),
    ("import", import_command, "nuScenes submission JSON / FutureDet result JSON → prediction table."),
    ("evaluate", evaluate_command, "Forecasting AP and friends → metrics + per-match tables."),
    ("export", export_command, "Prediction table → nuScenes detection submission JSON; tracks → tracking JSON."),
    ("evaluate-tracks", evaluate_tracks_command, "Tracking metrics of tracks tables (nuscenes-devkit TrackingEval: AMOTA, IDS, …)."),
    ("detect", detect_command, "Detections table; --simulated: noisy ground truth (seeded)."),
    ("track", track_command, "Detections → tracks (CenterPoint's greedy tracker; --oracle: ground-truth identities)."),
    ("run-baselines", run_baselines_command, "cp / cp-static / cv / cv-multi forecasts from detections or tracks."),
    ("report", report_command, "Paper tables (DuckDB SQL over metrics) and PR / BEV plots."),
    ("query", query_command, ("Read-only SQL over every table of a workspace (values as "
                              "stored: metrics.value is a fraction, 0.412, where reports "
                              "print percent, 41.2).")),
    ("train", train_command,
     "Train a model: detector, FutureDet, FaF* or Trajectron++-style (resumable)."),
    ("infer", infer_command,
     "Run a trained model → detections (detector) or predictions (FutureDet, FaF*; "
     "Trajectron from tracks)."),
]
for _name, _fn, _help in _COMMANDS:
    app.command(_name, help=_help)(_fn)
app.add_typer(experiment_app, name="experiment",
              help="A TOML grid of runs and decodings → one evaluation and a report (resumable).")


EXIT_INPUT = 2  # bad input: options, paths, files given by the user
EXIT_FAULT = 1  # the system failed the command: disk full, read-only, out of memory

_WRITE_ERRNOS = {errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM,
                 errno.EFBIG, errno.EISDIR, errno.ENOTDIR, errno.EEXIST, errno.ENOTEMPTY}


def _error(message: str, code: int = EXIT_INPUT) -> None:
    close_open_bars()  # the message on a line of its own, not glued to a bar's
    print(f"fd: error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(code)


def os_error_message(exc: OSError) -> str:
    """One line for an OSError: `cannot write PATH: strerror` for the errors of writing."""
    name = exc.filename2 or exc.filename
    reason = exc.strerror or str(exc) or type(exc).__name__
    if name is None:
        return reason
    if exc.errno in _WRITE_ERRNOS:
        return f"cannot write {name}: {reason}"
    return f"{name}: {reason}"


def _first_line(message: str) -> str:
    """A worker's error re-raised by torch's DataLoader ("Caught X in DataLoader worker
    process 0." + the worker's traceback): its last line, the error itself (an FdInputError's
    message bare, another error as `Type: message`)."""
    marker = "Original Traceback (most recent call last):"
    if marker in message:
        head, _, tail = message.partition(marker)
        last = [ln.strip() for ln in tail.strip().splitlines() if ln.strip()]
        if not last:
            return head.strip()
        # fd's own error needs no wrapper: "pipeline.errors.FdInputError: msg" → "msg"
        return re.sub(r"^(?:[\w.]+\.)?FdInputError: ", "", last[-1])
    return message


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point: runs `app`; bad input → one line on stderr, exit 2."""
    try:
        code = app(args=argv, standalone_mode=False)
    except FdInputError as exc:
        _error(_first_line(str(exc)))
    except typer.TyperException as exc:  # click's usage errors: bad or missing option, …
        ctx = getattr(exc, "ctx", None)
        hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        _error(exc.format_message() + hint)
    except (typer.Abort, KeyboardInterrupt):
        print("fd: interrupted", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    except OSError as exc:
        _error(_first_line(os_error_message(exc)), EXIT_FAULT)
    except MemoryError:
        _error("out of memory", EXIT_FAULT)
    if code == EXIT_INTERRUPTED:  # typer turns Ctrl-C into this exit code, silently
        print("fd: interrupted", file=sys.stderr)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
