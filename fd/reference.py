"""The per-command reference (docs/cli.md), generated from the CLI itself so it cannot drift:
every command's help, usage and options with their types, bounds and defaults.

    python -m fd.reference            # rewrite docs/cli.md
    python -m fd.reference --check    # exit 1 when docs/cli.md differs (tests/test_docs.py)
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer.main
from typer._click import Context

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def _commands(group, path: tuple[str, ...] = ()):
    """(path, command) of every leaf command under `group`, in the CLI's order (typer's own
    vendored click objects: duck-typed)."""
    ctx = Context(group, info_name="fd")
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if hasattr(cmd, "list_commands"):
            yield from _commands(cmd, (*path, name))
        else:
            yield (*path, name), cmd


def _type(p, ctx) -> str:
    """The value an option takes, as `--help` shows it: `<int range> 1<=x<=10000`."""
    if getattr(p, "is_flag", False):
        return "flag"
    shown = (p.display_type(ctx) or "").strip("<>")
    bounds = p._get_number_range_help_str() if hasattr(p, "_get_number_range_help_str") else None
    return (shown + (f" {bounds}" if bounds else "")).replace("|", " \\| ")


def _default(p) -> str:
    d = p.default
    if p.required:
        return "required"
    if d is None or d == () or d == []:
        return ""
    if getattr(p, "is_flag", False):
        return "on" if d else "off"
    return f"`{getattr(d, 'value', d)}`"


def _cell(text: str) -> str:
    return " ".join(str(text or "").split()).replace("|", "\\|").replace("<", "&lt;")


def cli_reference() -> str:
    """docs/cli.md's text."""
    from fd.cli import app

    root = typer.main.get_command(app)
    lines = ["# Command reference", "",
             ("Generated from the CLI by `python -m fd.reference` (tests/test_docs.py fails when "
             "it differs); `fd COMMAND --help` prints the same. What the commands do, with "
             "examples: [commands.md](commands.md)."), ""]
    for path, cmd in _commands(root):
        name = " ".join(("fd", *path))
        lines += [f"## `{name}`", "", _cell(cmd.help).split("\b")[0].strip(), ""]
        args = [p for p in cmd.params if p.param_type_name == "argument"]
        usage = " ".join([name, *(p.name.upper() for p in args), "[OPTIONS]"])
        lines += ["```", usage, "```", ""]
        opts = [p for p in cmd.params if p.param_type_name == "option"]
        if not opts and not args:
            continue
        lines += ["| option | value | default | meaning |", "|---|---|---|---|"]
        ctx = Context(cmd, info_name=name)
        for p in args:
            lines.append(f"| `{p.name.upper()}` | {_type(p, ctx)} | {_default(p)} | "
                         f"{_cell(getattr(p, 'help', ''))} |")
        for p in opts:
            names = ", ".join(f"`{o}`" for o in (*p.opts, *p.secondary_opts))
            lines.append(f"| {names} | {_type(p, ctx)} | {_default(p)} | {_cell(p.help)} |")
        lines.append("")
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = cli_reference()
    if "--check" in argv:
        if not DOC.is_file() or DOC.read_text() != text:
            print(f"{DOC} is out of date: run `python -m fd.reference`", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
