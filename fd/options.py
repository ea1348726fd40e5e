"""Option parsing shared by every command: comma lists, integer lists, enum choices.

Enum-valued options are declared with their enum type in the typer signature, so click checks
them; `fd.cli.main` turns any usage error into one `fd: error: …` line with exit code 2.
"""

from __future__ import annotations

from pipeline.errors import FdInputError


def csv_list(value: str, option: str) -> list[str]:
    """"a, b,,c" → ["a", "b", "c"]; an empty list is an error naming `option`."""
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise FdInputError(f"{option}: empty list")
    return items


def int_list(value: str, option: str) -> list[int]:
    """"1,5" → [1, 5]."""
    try:
        return [int(v) for v in csv_list(value, option)]
    except ValueError as exc:
        raise FdInputError(f"{option}: expected comma-separated integers, got {value!r}") from exc
