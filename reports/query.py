"""`fd query`: read-only DuckDB SQL over every table of a workspace.

Every folder of `.parquet` files and every `.parquet` file directly under the workspace, and
under `W/eval/`, becomes a view named after it (folder name, or file stem), if that name is a
plain SQL identifier: `samples`, `sweeps`, `gt_tracks`, `gt_boxes`, `detections`,
`predictions`, `metrics`, `matches`, `train_log`, … A name found at the top level wins over the
same name under `eval/`. The database is in memory; after the views are made, file access is
limited to exactly the registered files and then external access is switched off, so a query can
neither read other files nor write anything. Only one SELECT (or WITH … SELECT) statement runs.

A table whose files cannot be read (a corrupt or truncated Parquet file) fails only the queries
that name it, with one line naming the table and the file; the other views work as usual.
"""

from __future__ import annotations

import contextlib
import decimal
import enum
import json
import math
import re
import signal
import threading
from pathlib import Path

import duckdb
import pyarrow as pa

from pipeline.errors import FdInputError
from reports.tabular import csv_text, markdown_text

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class OutputFormat(str, enum.Enum):
    MARKDOWN = "markdown"
    CSV = "csv"
    JSON = "json"


def _parquet_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("*.parquet") if p.is_file() and not p.name.startswith("."))


def workspace_tables(root: Path) -> dict[str, list[Path]]:
    """Table name → its Parquet files (absolute paths), for a workspace folder."""
    root = Path(root)
    if not root.is_dir():
        raise FdInputError(f"workspace not found: {root}")
    tables: dict[str, list[Path]] = {}
    for base in (root, root / "eval"):
        if not base.is_dir():
            continue
        for entry in sorted(base.iterdir()):
            if entry.name.startswith(".") or (base == root and entry.name == "eval"):
                continue
            if entry.is_dir():
                name, files = entry.name, _parquet_files(entry)
            elif entry.is_file() and entry.suffix == ".parquet":
                name, files = entry.stem, [entry]
            else:
                continue
            if files and _IDENT.match(name) and name not in tables:
                tables[name] = [f.resolve() for f in files]
    return tables


def _sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


UNREADABLE = "fd_unreadable_tables"  # (name, reason) of the tables whose view failed


def connect(tables: dict[str, list[Path]],
            empty: dict[str, pa.Schema] | None = None) -> duckdb.DuckDBPyConnection:
    """In-memory DuckDB with one view per table and external access then disabled.

    A table DuckDB cannot read becomes a view that raises its reason when a row is read, and
    a row of UNREADABLE, which `execute` checks before running a query that names it. `empty`:
    tables to provide with no rows where `tables` lacks them (a report's optional input)."""
    con = duckdb.connect(":memory:")
    for name, schema in (empty or {}).items():
        if name not in tables:
            con.register(name, schema.empty_table())
    con.execute(f"CREATE TEMP TABLE {UNREADABLE} (name VARCHAR, reason VARCHAR)")
    allowed: list[str] = []
    for name, files in tables.items():
        lst = "[" + ", ".join(_sql_str(str(f)) for f in files) + "]"
        try:
            con.execute(f'CREATE VIEW "{name}" AS SELECT * FROM read_parquet({lst}, '
                        "union_by_name = true)")
        except duckdb.Error as exc:
            reason = f"cannot read table {name}: {_first_line(exc)}"
            con.execute(f"INSERT INTO {UNREADABLE} VALUES (?, ?)", [name, reason])
            con.execute(f'CREATE VIEW "{name}" AS SELECT 1 AS unreadable FROM range(1) '
                        f"WHERE error({_sql_str(reason)}) IS NULL")
        allowed += [str(f) for f in files]
    if allowed:
        con.execute("SET allowed_paths = [" + ", ".join(_sql_str(a) for a in allowed) + "]")
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def connect_workspace(root: Path) -> duckdb.DuckDBPyConnection:
    return connect(workspace_tables(root))


def check_read_only(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Raise FdInputError unless `sql` is exactly one SELECT / WITH … SELECT statement."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise FdInputError(f"bad SQL: {_one_line(exc)}") from exc
    if len(statements) != 1:
        raise FdInputError(f"give exactly one SQL statement (got {len(statements)})")
    if statements[0].type != duckdb.StatementType.SELECT:
        # the statement's own first word: DuckDB types INSTALL as LOAD, COPY … TO as COPY
        words = (getattr(statements[0], "query", "") or sql).split()
        first = words[0].upper() if words else statements[0].type.name
        raise FdInputError(f"only SELECT / WITH queries are allowed (read-only), got {first} "
                           "(fd query reads the workspace's tables; it loads no extension and "
                           "writes nothing)")


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())


def _first_line(exc: Exception) -> str:
    """DuckDB's message without the echoed SQL (`LINE 1: …` and its caret line)."""
    return " ".join(str(exc).split("\nLINE ")[0].split())


def execute(con: duckdb.DuckDBPyConnection, sql: str, params: dict | None = None) -> pa.Table:
    """Run one read-only query → Arrow table; bad SQL, or a query naming an unreadable
    table, raises FdInputError; Ctrl-C during the query raises KeyboardInterrupt."""
    check_read_only(con, sql)
    unreadable = dict(con.execute(f"SELECT lower(name), reason FROM {UNREADABLE}").fetchall())
    if unreadable:
        try:  # the connection's own get_table_names leaves views out: parse elsewhere
            named = {n.lower() for n in duckdb.connect(":memory:").get_table_names(sql)}
        except duckdb.Error:
            named = set()
        for name in sorted(named & unreadable.keys()):
            raise FdInputError(unreadable[name])
    with _ctrl_c_interrupts(con) as hit:
        try:
            return con.sql(sql, params=params or None).to_arrow_table()
        except (duckdb.Error, RuntimeError) as exc:
            if hit:  # DuckDB reports its interruption as an error of its own
                raise KeyboardInterrupt from exc
            if isinstance(exc, duckdb.Error):
                raise FdInputError(f"query failed: {_one_line(exc)}") from exc
            raise


@contextlib.contextmanager
def _ctrl_c_interrupts(con: duckdb.DuckDBPyConnection):
    """While the block runs, Ctrl-C interrupts the query (`con.interrupt()`) and is recorded
    in the yielded list, so the caller can raise KeyboardInterrupt for it."""
    hit: list[bool] = []
    if threading.current_thread() is not threading.main_thread():
        yield hit
        return

    def on_sigint(signum, frame):
        hit.append(True)
        con.interrupt()

    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield hit
    finally:
        signal.signal(signal.SIGINT, old)
    if hit:
        raise KeyboardInterrupt


def _json_default(v):
    """DuckDB values JSON lacks: DECIMAL/HUGEINT sums → int or float, dates etc. → text."""
    if isinstance(v, decimal.Decimal):
        return int(v) if v == v.to_integral_value() else float(v)
    return str(v)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def format_table(table: pa.Table, fmt: OutputFormat) -> str:
    """Arrow table → markdown (pipe table), CSV, or JSON (list of records)."""
    fmt = OutputFormat(fmt)
    rows = table.to_pylist()
    cols = table.column_names
    if fmt is OutputFormat.JSON:
        return json.dumps(rows, indent=2, default=_json_default) + "\n"
    if fmt is OutputFormat.CSV:
        return csv_text(cols, [[r[c] for c in cols] for r in rows])
    return markdown_text(cols, [[_cell(r[c]) for c in cols] for r in rows])


def query_workspace(root: Path, sql: str, fmt: OutputFormat = OutputFormat.MARKDOWN) -> str:
    """Run `sql` over the views of workspace `root`; return the formatted result."""
    tables = workspace_tables(root)
    if not tables:
        raise FdInputError(f"no tables (Parquet files or folders) in workspace {root}")
    con = connect(tables)
    try:
        return format_table(execute(con, sql), fmt)
    finally:
        con.close()
