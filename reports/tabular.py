"""Plain-text table writers shared by `fd query` and `fd report`: CSV and markdown pipe tables."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence


def csv_text(columns: Sequence[str], rows: Sequence[Sequence]) -> str:
    """Header + rows as CSV (`\\n` line ends); None becomes an empty field."""
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(columns)
    for r in rows:
        wr.writerow(["" if v is None else v for v in r])
    return buf.getvalue()


def markdown_text(header: Sequence[str], cells: Sequence[Sequence[str]],
                  align: Sequence[str] | None = None) -> str:
    """A markdown pipe table; `align` holds one `---` / `---:` marker per column (default
    left). `|` inside a cell is escaped."""
    align = list(align) if align is not None else ["---"] * len(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in cells]
    return "\n".join(lines) + "\n"
