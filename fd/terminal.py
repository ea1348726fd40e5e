"""Printing tables where the output goes: a terminal gets a rich table that fits its width
(columns folded, never cut); a pipe, a file or a CI log gets the same table as a markdown pipe
table printed whole — no line of it wrapped at rich's 80-column default — and text verbatim."""

from __future__ import annotations

from collections.abc import Sequence

from rich.console import Console
from rich.table import Table

from reports.tabular import markdown_text


def console(stderr: bool = False) -> Console:
    """A rich console whose text lines are never wrapped at its width (a path or a message
    stays one line in a log; a terminal wraps it itself); tables still fit the width."""
    return Console(stderr=stderr, soft_wrap=True)


def print_text(console: Console, text: str) -> None:
    """`text` as is: no markup, no highlighting, no wrapping at the console's width."""
    console.print(text.rstrip("\n"), markup=False, highlight=False, soft_wrap=True)


def column_groups(widths: Sequence[int], keys: int, width: int) -> list[list[int]]:
    """Column indices of each table to print so that every table, its `keys` leading columns
    repeated, is at most `width` characters wide (a column takes its text width + 3 for the
    padding and border, a table 1 more); one group when all fit. A column too wide to share
    a table with the keys gets a table of its own (rich then folds its cells)."""
    cost = [w + 3 for w in widths]
    base = 1 + sum(cost[:keys])
    groups: list[list[int]] = []
    for i in range(keys, len(widths)):
        if groups and base + sum(cost[j] for j in groups[-1]) + cost[i] <= width:
            groups[-1].append(i)
        else:
            groups.append([i])
    return [list(range(keys)) + g for g in groups] or [list(range(len(widths)))]


def print_table(console: Console, title: str, columns: Sequence[str],
                rows: Sequence[Sequence[str]], *, right: Sequence[str] = (),
                notes: Sequence[str] = (), keys: int = 1) -> None:
    """A table of strings. On a terminal: rich tables within `console.width`, the columns
    split over as many tables as needed, each repeating the `keys` leading columns; elsewhere
    (pipe, file, log): `title`, one markdown table and `notes`, each line whole."""
    if console.is_terminal:
        widths = [max([len(c), *(len(r[i]) for r in rows)]) for i, c in enumerate(columns)]
        groups = column_groups(widths, keys, console.width)
        for n, group in enumerate(groups):
            part = f" ({n + 1}/{len(groups)})" if len(groups) > 1 else ""
            table = Table(title=title + part)
            for i in group:
                table.add_column(columns[i], justify="right" if columns[i] in right else "left",
                                 overflow="fold")
            for r in rows:
                table.add_row(*(r[i] for i in group))
            console.print(table)
        for n in notes:
            console.print(n, markup=False, highlight=False)
        return
    align = ["---:" if c in right else "---" for c in columns]
    body = markdown_text(list(columns), [list(r) for r in rows], align)
    print_text(console, "\n".join([title, "", body.rstrip("\n"), *(["", *notes] if notes else [])]))


def print_pairs(console: Console, title: str, pairs: Sequence[tuple[str, str]]) -> None:
    """A two-column key / value summary (`print_table` without a header on a terminal)."""
    print_table(console, title, ["item", "value"], [list(p) for p in pairs])
