"""Workspace I/O: atomic Parquet/JSON writes, table reading, resolved-config records."""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FdInputError


def _tmp_beside(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temp path beside `path` (same folder, dot-named); on success it is renamed to
    `path` (atomic), on any error it is removed and the error propagates."""
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_parquet_atomic(table: pa.Table, path: Path) -> Path:
    """Write `table` to `path` (zstd) via a temp file in the same folder, then rename."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return Path(path)


def write_bytes_atomic(data: bytes, path: Path) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, enums, paths, tuples → plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    return obj


def write_json_atomic(obj: Any, path: Path) -> Path:
    text = json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n"
    return write_bytes_atomic(text.encode(), path)


def read_table(path: Path, name: str = "table", *, columns: Sequence[str] | None = None,
               read_dictionary: Sequence[str] = ()) -> pa.Table:
    """Read a Parquet file, or a folder of them (sorted, dot-files skipped), as one table with
    one chunk per file. Raises FdInputError when missing, empty or unreadable.

    columns: read only these (all if None); read_dictionary: these columns, where present,
    come back dictionary-encoded (skips hashing millions of repeated strings).

    `pq.ParquetFile` rather than `pq.read_table`: the latter imports pyarrow.dataset (≈ 0.5 s)
    and splits columns into many chunks. Memory-mapped: compressed pages are read from the
    page cache instead of being copied into fresh buffers first (several times less system
    time on VMs where first-touch memory is slow).
    """
    path = Path(path)
    if not path.exists():
        raise FdInputError(f"{name} not found: {path}")
    files = sorted(p for p in path.glob("*.parquet") if not p.name.startswith(".")) \
        if path.is_dir() else [path]
    if not files:
        raise FdInputError(f"{name} folder holds no .parquet files: {path}")
    try:
        parts = []
        for f in files:
            names = pq.read_schema(f).names
            pf = pq.ParquetFile(f, memory_map=True,
                                read_dictionary=[n for n in read_dictionary if n in names])
            parts.append(pf.read(columns=None if columns is None else list(columns)))
        return pa.concat_tables(parts, promote_options="default") if len(parts) > 1 \
            else parts[0]
    except (pa.ArrowInvalid, OSError) as exc:
        raise FdInputError(f"cannot read {name} {path}: {exc}") from exc


def check_writable_dir(path: Path) -> Path:
    """Create `path` (and parents) or raise FdInputError if it cannot be written."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = _tmp_beside(path / ".probe")
        probe.unlink()
    except OSError as exc:
        raise FdInputError(f"output folder is not writable: {path} ({exc.strerror})") from exc
    return path
