"""A workspace folder: the Parquet tables of one dataset and everything computed from it."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.io import read_table

PREPARE_CONFIG = "prepare.json"
DATASET_TABLES = ("samples", "sweeps", "gt_tracks", "gt_boxes")


@dataclass(frozen=True)
class Workspace:
    """Paths of a workspace. Dataset tables are folders of per-scene Parquet files."""

    root: Path

    def table_path(self, name: str) -> Path:
        return Path(self.root) / name

    def read(self, name: str, *, columns: Sequence[str] | None = None,
             read_dictionary: Sequence[str] = ()) -> pa.Table:
        """Read a table by name (`samples`, `gt_tracks`, …) as one Arrow table (options as
        `pipeline.io.read_table`)."""
        return read_table(self.table_path(name), name, columns=columns,
                          read_dictionary=read_dictionary)

    def prepare_config(self) -> dict:
        path = Path(self.root) / PREPARE_CONFIG
        if not path.exists():
            raise FdInputError(f"{self.root} is not a prepared workspace (no {PREPARE_CONFIG}); "
                               "run `fd prepare` first")
        return json.loads(path.read_text())

    @property
    def dataroot(self) -> Path:
        """The nuScenes dataroot the workspace was prepared from (lidar paths are relative to it)."""
        cfg = self.prepare_config()
        return Path(cfg.get("dataroot") or cfg["config"]["dataroot"])

    def require_dataset(self) -> None:
        self.prepare_config()
        for name in DATASET_TABLES:
            if not self.table_path(name).exists():
                raise FdInputError(f"workspace {self.root} lacks table {name}; rerun `fd prepare`")
