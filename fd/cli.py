"""The `fd` command line: a thin typer layer over the stage and method functions.

Every command raises `FdInputError` for bad input, and click raises a usage error for a bad
option; `main` turns either into one line `fd: error: …` on stderr and exit code 2. A fault
of the system the command runs on (`OSError`: a read-only or full output location, a lost
file; `MemoryError`) is one line `fd: error: …` with exit code 1; Ctrl-C is `fd: interrupted`
with exit code 130. Outputs are written atomically, so a failed command changes no output.
"""

from __future__ import annotations

import errno
import importlib
import re
import sys

import typer
import typer.main

from fd.options import EXIT_INTERRUPTED, FdGroup
from pipeline import __version__
from pipeline.errors import FdInputError
from pipeline.progress import close_open_bars

# In fd's workflow order: name, (module, attribute), help. A command's module is imported when
# that command runs or shows its help (`fd query` loads neither torch's nor the experiment's
# modules; each fd process used to import all seven: 0.09–0.19 s of CPU more,
# benchmarks/startup.py).
_COMMANDS = [
    ("demo", ("fd.commands.demo", "demo_command"),
     "Main job: synth → prepare → simulated detector → baselines → evaluate → report."),
    ("prepare", ("fd.commands.data", "prepare_command"),
     "nuScenes (real or simulated) → Parquet tables with motion subclasses."),
    ("synth", ("fd.commands.data", "synth_command"),
     "Write a simulated nuScenes-format LiDAR world (the embedded default dataset)."),
    ("import", ("fd.commands.scoring", "import_command"),
     "nuScenes submission JSON / FutureDet result JSON → prediction table."),
    ("evaluate", ("fd.commands.scoring", "evaluate_command"),
     "Forecasting AP and friends → metrics + per-match tables."),
    ("export", ("fd.commands.scoring", "export_command"),
     "Prediction table → nuScenes detection submission JSON; tracks → tracking JSON."),
    ("evaluate-tracks", ("fd.commands.scoring", "evaluate_tracks_command"),
     "Tracking metrics of tracks tables (nuscenes-devkit TrackingEval: AMOTA, IDS, …)."),
    ("detect", ("fd.commands.detections", "detect_command"),
     "Detections table; --simulated: noisy ground truth (seeded)."),
    ("track", ("fd.commands.detections", "track_command"),
     "Detections → tracks (CenterPoint's greedy tracker; --oracle: ground-truth identities)."),
    ("run-baselines", ("fd.commands.detections", "run_baselines_command"),
     "cp / cp-static / cv / cv-multi forecasts from detections or tracks."),
    ("report", ("fd.commands.results", "report_command"),
     "Paper tables (DuckDB SQL over metrics) and PR / BEV plots."),
    ("query", ("fd.commands.results", "query_command"),
     ("Read-only SQL over every table of a workspace (values as stored: metrics.value is a "
      "fraction, 0.412, where reports print percent, 41.2).")),
    ("train", ("fd.commands.models", "train_command"),
     "Train a model: detector, FutureDet, FaF* or Trajectron++-style (resumable)."),
    ("infer", ("fd.commands.models", "infer_command"),
     ("Run a trained model → detections (detector) or predictions (FutureDet, FaF*; "
      "Trajectron from tracks).")),
    ("experiment", ("fd.commands.experiment", "app"),
     "A TOML grid of runs and decodings → one evaluation and a report (resumable)."),
]
_BY_NAME = {name: (where, help) for name, where, help in _COMMANDS}


def _load_command(name: str):
    """The click command (or group, for a typer app) of `name`, its module imported now."""
    (module, attr), help = _BY_NAME[name]
    obj = getattr(importlib.import_module(module), attr)
    if isinstance(obj, typer.Typer):
        cmd = typer.main.get_command(obj)
    else:
        one = typer.Typer(add_completion=False)
        one.command(name, help=help)(obj)
        cmd = typer.main.get_command(one)  # a one-command app is that command
    cmd.name, cmd.help = name, help
    return cmd


class _Root(FdGroup):
    """fd's group: its commands are `_COMMANDS`, each loaded when asked for (click's lazy
    group)."""

    def list_commands(self, ctx):
        return [name for name, _, _ in _COMMANDS]

    def get_command(self, ctx, cmd_name):
        if cmd_name in _BY_NAME and cmd_name not in self.commands:
            self.add_command(_load_command(cmd_name), cmd_name)
        return super().get_command(ctx, cmd_name)


app = typer.Typer(
    name="fd",
    cls=_Root,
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
