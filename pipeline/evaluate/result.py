"""What an evaluation returns: the metrics table, the (lazily built) matches, the config and
an input summary; and the stage timer recorded in that summary."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import FdInputError
from pipeline.evaluate.config import ALL, EvalConfig
from pipeline.evaluate.matches import MATCHES_ENCODED, MatchParts, write_matches
from pipeline.io import check_writable_dir
from pipeline.schemas import MATCHES
from pipeline.workspace import OutputKind, check_output_path

# the files of an evaluation folder (metric_differences only with --bootstrap; the seed_ tables
# only for methods grouped by training seed: fd experiment's seeds)
OUTPUT_FILES = ("metrics.parquet", "metric_differences.parquet", "seed_metrics.parquet",
                "seed_differences.parquet", "matches.parquet", "evaluate.json")


class Timings(dict):
    """Wall seconds per stage (`load`, `match`, `metrics`, `bootstrap`, `write`), summed over uses of
    `with timings(stage): …`."""

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[stage] = self.get(stage, 0.0) + time.perf_counter() - t0


@dataclass
class EvalResult:
    """metrics (schemas.METRICS), matches (schemas.MATCHES), the config and an input summary.

    The matches rows (millions for nuScenes val) are built only when asked for, or streamed
    part by part to a file by `write_matches`.
    """

    metrics: pa.Table
    config: EvalConfig
    summary: dict = field(default_factory=dict)
    match_parts: MatchParts | None = field(default=None, repr=False)
    differences: pa.Table | None = None  # schemas.METRIC_DIFFERENCES, with --bootstrap
    seeds: tuple[pa.Table, pa.Table] | None = None  # seeds.SEED_METRICS, SEED_DIFFERENCES
    _encoded: pa.Table | None = field(default=None, repr=False)
    _matches: pa.Table | None = field(default=None, repr=False)

    @property
    def matches_encoded(self) -> pa.Table:
        """MATCHES with dictionary-encoded string columns (cheaper to build and filter)."""
        if self._encoded is None:
            self._encoded = MATCHES_ENCODED.empty_table() if self.match_parts is None \
                else self.match_parts.table()
        return self._encoded

    @property
    def matches(self) -> pa.Table:
        """The per-match table with exactly the schemas.MATCHES types."""
        if self._matches is None:
            self._matches = self.matches_encoded.cast(MATCHES)
        return self._matches

    @property
    def num_matches(self) -> int:
        """Rows of the matches table (without building it)."""
        return 0 if self.match_parts is None else self.match_parts.num_rows

    def write_matches(self, path: Path) -> Path:
        """Write the matches table to `path` atomically, one row group per part."""
        if self._encoded is not None or self.match_parts is None:
            return write_matches([self.matches_encoded], path)
        return write_matches(self.match_parts.tables(), path)

    def value(self, metric: str, *, method: str | None = None, cls: str = "car",
              subclass: str = ALL, k: int = 1, threshold_m: float | None = None) -> float:
        """One metric value (None threshold: the average over thresholds)."""
        m = self.metrics
        mask = (pc.equal(m["metric"], metric).to_numpy(zero_copy_only=False)
                & pc.equal(m["class"], cls).to_numpy(zero_copy_only=False)
                & pc.equal(m["subclass"], subclass).to_numpy(zero_copy_only=False)
                & (m["k"].to_numpy() == k))
        if method is not None:
            mask &= pc.equal(m["method"], method).to_numpy(zero_copy_only=False)
        th = m["threshold_m"].to_numpy(zero_copy_only=False)
        mask &= np.isnan(th) if threshold_m is None else np.isclose(th, threshold_m)
        vals = m["value"].to_numpy(zero_copy_only=False)[mask]
        if vals.size != 1:
            raise KeyError(f"{vals.size} rows for {metric} {method} {cls} {subclass} k={k} "
                           f"threshold={threshold_m}")
        return float(vals[0])


def check_eval_out(out: Path) -> None:
    """Raise FdInputError unless `out` may be replaced by an evaluation's set of files: not in
    a workspace's table folders (`check_output_path`), writable, and new, empty or holding
    only an evaluation's files (and temporaries of a killed write)."""
    check_output_path(out, OutputKind.FOLDER)
    check_writable_dir(out)
    if out.is_dir():
        foreign = sorted(e.name for e in out.iterdir() if e.name not in OUTPUT_FILES
                         and not (e.name.startswith(".") and e.name.endswith(".tmp")))
        if foreign:
            raise FdInputError(f"--out {out} holds files that are not an evaluation's "
                               f"({', '.join(foreign[:3])}); an evaluation replaces its "
                               "folder whole: give a new or an evaluation folder")
