"""Option parsing shared by every command: comma lists, integer lists, devices, bounds.

Enum-valued options are declared with their enum type in the typer signature, so click checks
them; `fd.cli.main` turns any usage error into one `fd: error: …` line with exit code 2.
"""

from __future__ import annotations

import re
from pathlib import Path

from typer.core import TyperCommand, TyperGroup

from pipeline.errors import FdInputError
from pipeline.io import check_writable_dir
from pipeline.workspace import OutputKind, check_output_path

EXIT_INTERRUPTED = 130  # Ctrl-C, as shells report SIGINT
SEED_MAX = 2**32 - 1  # numpy's seed range
WORKERS_MAX = 64
_DEVICE = re.compile(r"^(cpu|cuda(:\d{1,2})?)$")
DEVICE_HELP = "cpu, cuda or cuda:N (default: cuda if available, else cpu)."


def csv_list(value: str, option: str) -> list[str]:
    """"a, b,,c" → ["a", "b", "c"]; an empty list is an error naming `option`."""
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise FdInputError(f"{option}: empty list")
    return items


def int_list(value: str, option: str, lo: int | None = None, hi: int | None = None
             ) -> list[int]:
    """"1,5" → [1, 5]; each value must lie in lo..hi (where given)."""
    try:
        values = [int(v) for v in csv_list(value, option)]
    except ValueError as exc:
        raise FdInputError(f"{option}: expected comma-separated integers, got {value!r}") from exc
    bad = [v for v in values if (lo is not None and v < lo) or (hi is not None and v > hi)]
    if bad:
        raise FdInputError(f"{option}: values must be in {lo}..{hi}, got {bad[0]}")
    return values


def device(value: str | None) -> str | None:
    """A torch device name: cpu, cuda or cuda:N (None = the best available)."""
    if value is not None and not _DEVICE.match(value.strip()):
        raise FdInputError(f"--device: expected cpu, cuda or cuda:N, got {value!r}")
    return value.strip() if value is not None else None


def output(path: Path | None, kind: OutputKind, option: str = "--out") -> Path | None:
    """`path` once `pipeline.workspace.check_output_path` accepts it and its folder is
    writable (`pipeline.io.check_writable_dir`; None passes). Creates nothing."""
    if path is None:
        return None
    path = check_output_path(Path(path), kind, option)
    check_writable_dir(path.parent if kind is OutputKind.FILE else path)
    return path


def _quiet_flags(cmd, ctx) -> None:
    """Flags take no value: show no `<bool>` type beside them in `--help` (typer's default)."""
    params = list(getattr(cmd, "params", []))
    helper = cmd.get_help_option(ctx) if ctx is not None else None
    for p in params + ([helper] if helper is not None else []):
        if getattr(p, "is_flag", False) and p.metavar is None:
            p.metavar = ""


class FdCommand(TyperCommand):
    """A typer command whose flags show no `<bool>` metavar in `--help`."""

    def get_params(self, ctx):
        _quiet_flags(self, ctx)
        return super().get_params(ctx)


class FdGroup(TyperGroup):
    """A typer group that gives its subcommands (and nested groups' subcommands) and its own
    flags `FdCommand`'s help."""

    def get_params(self, ctx):
        _quiet_flags(self, ctx)
        return super().get_params(ctx)

    def get_command(self, ctx, cmd_name):
        cmd = super().get_command(ctx, cmd_name)
        if cmd is not None and not isinstance(cmd, (FdCommand, FdGroup)):
            cmd.__class__ = FdGroup if isinstance(cmd, TyperGroup) else FdCommand
        return cmd
