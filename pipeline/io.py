"""Workspace I/O: atomic Parquet/JSON writes and folder sets, table and JSON reading.

Temporaries are dot-named beside their target: `.<name>.<random>.tmp` (a file, or a folder for
`atomic_dir`); the next write of the same target removes any left by a killed process. Written
files and folders get the user's umask (not mkstemp's 0600).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import enum
import errno
import functools
import glob
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import FdInputError


@functools.cache
def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _remove_stale(path: Path) -> None:
    """Remove temporaries of `path` (`.<name>.*.tmp`, files or folders) left by a killed run."""
    if not path.parent.is_dir():
        return
    for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        if stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)


def _tmp_beside(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
    finally:
        os.close(fd)
    return Path(tmp)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temp path beside `path` (same folder, dot-named); on success it is renamed to
    `path` (atomic), on any error it is removed and the error propagates."""
    path = Path(path)
    try:
        _remove_stale(path)
        tmp = _tmp_beside(path)
    except OSError as exc:
        raise write_error(exc, path) from exc
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise write_error(exc, path) from exc
        raise


_ERRNO_IN_TEXT = re.compile(r"\[errno (\d+)\]", re.IGNORECASE)


def write_error(exc: OSError, path: Path) -> OSError:
    """`exc` as an OSError naming the target `path` (not a temporary) and its errno, also
    where the writer (pyarrow) only put "[errno N]" into its message."""
    code = exc.errno
    if code is None and (m := _ERRNO_IN_TEXT.search(str(exc))):
        code = int(m.group(1))
    reason = os.strerror(code) if code else (exc.strerror or str(exc))
    return OSError(code, reason, str(path))


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux renameat2 RENAME_EXCHANGE); False where the
    system cannot."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield an empty temp folder beside `path`; on success it replaces `path` (a folder, or
    nothing) as a whole, so readers see the old set of files or the new one, never a mix. On
    any error the temp folder is removed and the error propagates."""
    path = Path(path)
    try:
        _remove_stale(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    except OSError as exc:
        raise write_error(exc, path) from exc
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        if not path.exists():
            os.replace(tmp, path)
        elif _exchange(tmp, path):  # tmp now holds the old set
            shutil.rmtree(tmp, ignore_errors=True)
        else:  # no atomic exchange: old set aside under a temp name, then the new one in
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp",
                                        dir=path.parent))
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise write_error(exc, path) from exc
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


def read_json(path: Path, what: str = "JSON file") -> Any:
    """Parse a JSON file; missing, unreadable, non-UTF-8, malformed or too deeply nested
    (RecursionError) input raises FdInputError naming `what` and the path."""
    path = Path(path)
    if not path.is_file():
        raise FdInputError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_bytes())
    except RecursionError as exc:
        raise FdInputError(f"{what} {path} is nested too deeply") from exc
    except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
        raise FdInputError(f"{what} {path} is not valid JSON: {exc}") from exc
    except OSError as exc:
        raise FdInputError(f"cannot read {what} {path}: {exc.strerror}") from exc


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
    """Raise FdInputError unless folder `path` exists and is writable, or could be created
    (its nearest existing ancestor is a writable folder). Creates nothing: a command that
    fails later leaves no empty output folder behind (writers create parents as they write)."""
    path = Path(path)
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise FdInputError(f"output folder is not writable: {path} ({probe} is not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        reason = "read-only file system" if _read_only_fs(probe) else "permission denied"
        raise FdInputError(f"output folder is not writable: {path} ({reason})")
    return path


def _read_only_fs(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False
