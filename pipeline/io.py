"""Workspace I/O: atomic Parquet/JSON writes, table reading, resolved-config records."""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import tempfile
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


def write_parquet_atomic(table: pa.Table, path: Path) -> Path:
    """Write `table` to `path` via a temp file in the same folder, then rename (atomic)."""
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomic(data: bytes, path: Path) -> Path:
    path = Path(path)
    tmp = _tmp_beside(path)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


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


def read_table(path: Path, name: str = "table") -> pa.Table:
    """Read a Parquet file or a folder of Parquet files as one table."""
    path = Path(path)
    if not path.exists():
        raise FdInputError(f"{name} not found: {path}")
    try:
        if path.is_dir():
            files = sorted(p for p in path.glob("*.parquet") if not p.name.startswith("."))
            if not files:
                raise FdInputError(f"{name} folder holds no .parquet files: {path}")
            return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
        return pq.read_table(path)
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
