"""The `matches` table: one row per evaluated detection per (class, K, threshold pair), built
from the per-part arrays of the driver, and its Parquet file."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.evaluate.arrays import narrow_int
from pipeline.evaluate.ground_truth import GroundTruth, Samples
from pipeline.evaluate.predictions import Hypotheses
from pipeline.io import atomic_path
from pipeline.schemas import MATCHES, SUBCLASSES


@dataclass(frozen=True, eq=False)
class MatchPart:
    """The outcome of one (class, K, threshold pair) for its n evaluated detections, in
    matching order (method, sample, then score descending)."""

    cls: int  # index of the class in the evaluated classes
    k: int
    threshold_m: float
    final_threshold_m: float  # NaN when the horizon is 0
    det: np.ndarray  # (n,) index into Hypotheses detections
    hyp: np.ndarray  # (n,) the hypothesis evaluated (index into Hypotheses hypotheses)
    gt: np.ndarray  # (n,) matched GroundTruth row, −1 if none
    tp_det: np.ndarray  # (n,) bool
    tp_f: np.ndarray  # (n,) bool
    ignored: np.ndarray  # (n,) bool: matched to GT that neither counts nor is dropped
    ade: np.ndarray  # (n,) m, NaN unless tp_det
    fde: np.ndarray  # (n,) m, NaN unless tp_det
    pred_subclass: np.ndarray  # (n,) int8 code of the evaluated hypothesis, −1 if none
    gt_subclass: np.ndarray  # (n,) int8 code of the matched GT, −1 if none

    @property
    def label(self) -> np.ndarray:
        """(n,) int8 subclass a prediction counts in: its GT's if a TP, else its own."""
        return np.where(self.tp_det, self.gt_subclass, self.pred_subclass)


def _dict_strings(codes: np.ndarray, names: Sequence[str]) -> pa.Array:
    """int codes (−1 = NULL) into `names` → string array through a dictionary (fast for many
    rows) of only the names used; the index type is the narrowest that holds len(names), so
    every part of one evaluation has the same schema. `names` must be unique: with repeated
    values (or past Parquet's dictionary page limit) the writer falls back to plain encoding
    and leaves an unread page of arbitrary bytes in the file (equal tables, unequal files)."""
    codes = np.asarray(codes)
    null = codes < 0
    used = np.bincount(codes[~null], minlength=len(names)) > 0
    remap = np.cumsum(used) - 1  # old code → index among the used names
    idx = pa.array(np.where(null, 0, remap[np.maximum(codes, 0)]).astype(
        narrow_int(len(names)), copy=False), mask=null if null.any() else None)
    kept = np.asarray(names, dtype=object)[used]
    return pa.DictionaryArray.from_arrays(idx, pa.array(kept.tolist(), pa.string()))


def _masked(values: np.ndarray) -> pa.Array:
    """float array with NaN → NULL."""
    nan = np.isnan(values)
    return pa.array(values, mask=nan if nan.any() else None)


MATCHES_ENCODED = pa.schema([
    pa.field(f.name, pa.dictionary(pa.int32(), pa.string())) if pa.types.is_string(f.type)
    else f for f in MATCHES])


@dataclass(frozen=True, eq=False)
class MatchParts:
    """The parts of one evaluation, and what turns them into MATCHES rows."""

    parts: list[MatchPart]
    hyps: Hypotheses
    samples: Samples
    gt: GroundTruth
    classes: tuple[str, ...]

    @property
    def num_rows(self) -> int:
        return sum(p.det.size for p in self.parts)

    def table(self) -> pa.Table:
        """All rows, string columns dictionary-encoded."""
        return matches_table(self.parts, self.hyps, self.samples, self.gt, self.classes)

    def tables(self) -> Iterator[pa.Table]:
        """The rows part by part (one full-size table never exists at once)."""
        for p in self.parts:
            yield matches_table([p], self.hyps, self.samples, self.gt, self.classes)


def matches_table(parts: Sequence[MatchPart], hyps: Hypotheses, s: Samples, gt: GroundTruth,
                  classes: Sequence[str]) -> pa.Table:
    """The MATCHES rows of `parts`, string columns dictionary-encoded.

    Columns are gathered straight into their final dtype (≈ 3.5 M rows for nuScenes val):
    each full-length temporary costs tens of MB of fresh memory."""
    if not parts:
        return MATCHES_ENCODED.empty_table()
    sizes = [p.det.size for p in parts]

    def cat(key, dtype):
        return np.concatenate([np.asarray(getattr(p, key), dtype) for p in parts])

    def gather(values, key):  # values[p.<key>] of every part, concatenated
        return np.concatenate([values[getattr(p, key)] for p in parts])

    def rep(key, dtype):
        return np.repeat(np.array([getattr(p, key) for p in parts], dtype), sizes)

    hyp_id = hyps.hyp_id.astype(np.int16)
    gt_row = cat("gt", np.int32)
    inst, inst_names = gt.instance_codes  # a dictionary of unique tokens, not one per GT row
    cols = {
        "method": _dict_strings(gather(hyps.method, "det"), hyps.methods),
        "sample_token": _dict_strings(gather(hyps.sample_idx, "det"), s.tokens.tolist()),
        "detection_id": pa.array(gather(hyps.detection_id, "det")),
        "class": _dict_strings(rep("cls", np.int8), classes),
        "k": pa.array(rep("k", np.int16)),
        "threshold_m": pa.array(rep("threshold_m", np.float64)),
        "final_threshold_m": _masked(rep("final_threshold_m", np.float64)),
        "hypothesis": pa.array(gather(hyp_id, "hyp")),
        "detection_score": pa.array(gather(hyps.score, "det")),
        "forecast_score": pa.array(gather(hyps.hyp_forecast_score, "hyp")),
        "instance_token": _dict_strings(np.where(gt_row >= 0, inst[np.maximum(gt_row, 0)], -1),
                                        inst_names),
        "tp_det": pa.array(cat("tp_det", bool)),
        "tp_f": pa.array(cat("tp_f", bool)),
        "ignored": pa.array(cat("ignored", bool)),
        "ade_m": _masked(cat("ade", np.float64)),
        "fde_m": _masked(cat("fde", np.float64)),
        "pred_subclass": _dict_strings(cat("pred_subclass", np.int8), SUBCLASSES),
        "gt_subclass": _dict_strings(cat("gt_subclass", np.int8), SUBCLASSES),
    }
    assert list(cols) == MATCHES.names
    return pa.table(cols)


_MATCHES_DICTIONARY = ["method", "sample_token", "class", "k", "threshold_m",
                       "final_threshold_m", "hypothesis", "instance_token", "pred_subclass",
                       "gt_subclass"]
_MATCHES_STATISTICS = ["method", "class", "k", "threshold_m", "final_threshold_m", "tp_det",
                       "tp_f", "ignored"]


def write_matches(tables: Iterable[pa.Table], path: Path) -> Path:
    """Write matches tables (MATCHES, string columns plain or dictionary-encoded), one row
    group or more each, atomically as one file.

    Written without the Arrow schema, so readers get exactly the MATCHES types (strings, not
    dictionaries) while the file keeps the dictionary encoding; lz4, dictionaries only where
    values repeat and statistics only on the key columns: ~3× faster than zstd with every
    default for millions of rows.
    """
    with atomic_path(path) as tmp:
        writer = None
        try:
            for table in tables:
                if writer is None:
                    writer = pq.ParquetWriter(
                        tmp, table.schema, compression="lz4", store_schema=False,
                        use_dictionary=_MATCHES_DICTIONARY, write_statistics=_MATCHES_STATISTICS)
                writer.write_table(table)
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            pq.write_table(MATCHES_ENCODED.empty_table(), tmp, store_schema=False)
    return Path(path)
