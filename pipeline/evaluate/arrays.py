"""Small array helpers of the evaluator: Arrow columns → numpy, string codes, group ranks."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


def narrow_int(n: int) -> type:
    """The narrowest signed integer type that holds 0 … n."""
    return next(t for t in (np.int8, np.int16, np.int32, np.int64) if n <= np.iinfo(t).max)


def ranks(counts: np.ndarray) -> np.ndarray:
    """Position of each item within its run of `counts` items: [2, 3] → [0, 1, 0, 1, 2]."""
    if counts.size == 0:
        return np.zeros(0, np.int64)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    return np.arange(int(counts.sum())) - np.repeat(starts, counts)


def column_np(col: pa.ChunkedArray) -> np.ndarray:
    """A NULL-free numeric column as numpy (a zero-copy view when it is one chunk)."""
    return col.chunk(0).to_numpy() if col.num_chunks == 1 else col.to_numpy()


def f64(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column as float64 with NULL → NaN (a read-only zero-copy view when it can)."""
    col = table.column(name)
    if col.null_count == 0 and col.type == pa.float64():
        arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
        return np.asarray(arr.to_numpy(zero_copy_only=False), np.float64)
    return np.asarray(col.cast(pa.float64()).fill_null(np.nan).to_numpy(), dtype=np.float64)


def encode(col: pa.ChunkedArray) -> tuple[np.ndarray, list]:
    """A string (or dictionary<string>) column → (int codes, list of the values used); codes
    of the narrowest integer type (millions of rows: int8 codes are a quarter of int32)."""
    if pa.types.is_dictionary(col.type):
        col = col.unify_dictionaries()
        if col.num_chunks == 0:
            return np.zeros(0, np.int64), []
        values = col.chunk(0).dictionary.to_pylist()
        itype = narrow_int(len(values))
        codes = np.concatenate([c.indices.to_numpy(zero_copy_only=False).astype(itype)
                                for c in col.chunks])
    else:
        enc = pc.dictionary_encode(col.combine_chunks())
        codes, values = enc.indices.to_numpy(zero_copy_only=False), enc.dictionary.to_pylist()
    used = np.zeros(len(values), bool)
    used[codes] = True  # (np.bincount would first widen millions of codes to int64)
    if used.all():
        return codes, values
    remap = np.cumsum(used) - 1
    return remap[codes], [v for v, u in zip(values, used) if u]
