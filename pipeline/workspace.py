"""A workspace folder: the Parquet tables of one dataset and everything computed from it."""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from pipeline.errors import FdInputError
from pipeline.io import read_json, read_table

PREPARE_CONFIG = "prepare.json"
PREPARE_PROGRESS = ".prepare-progress.json"  # written by fd prepare before any table
DATASET_TABLES = ("samples", "sweeps", "gt_tracks", "gt_boxes")
RESULT_TABLES = ("detections", "predictions")  # folders of one file per method


class OutputKind(enum.Enum):
    """What an output path names, for `check_output_path`."""

    FILE = "file"  # a file written whole (may go into W/detections/, W/predictions/)
    FOLDER = "folder"  # a folder replaced or filled by the command (evaluation, run, dataroot)
    WORKSPACE = "workspace"  # a workspace root (fd prepare, fd demo)


def resolve_table(workspace: Path, kind: str, name_or_path: str | Path) -> Path:
    """`NAME_OR_PATH` → an existing path: a file or folder as given, else
    W/<kind>/NAME.parquet (kind: detections, predictions, tracks). Raises FdInputError."""
    p = Path(name_or_path)
    if p.exists():
        return p
    cand = Path(workspace) / kind / f"{name_or_path}.parquet"
    if cand.exists():
        return cand
    have = sorted(f.stem for f in (Path(workspace) / kind).glob("*.parquet")
                  if not f.name.startswith(".")) if (Path(workspace) / kind).is_dir() else []
    writers = {"detections": "`fd detect --simulated`, `fd infer` or `fd import`",
               "tracks": "`fd track`", "predictions": "`fd run-baselines` or `fd infer`"}
    known = (f"{kind} in {Path(workspace) / kind}: {', '.join(have[:20])}" if have else
             f"no {kind} in {workspace} yet: {writers.get(kind, 'a command')} writes them")
    raise FdInputError(f"{kind} {str(name_or_path)!r} not found (neither a path nor {cand}); "
                       f"{known}")


def is_workspace_root(path: Path) -> bool:
    """A prepared workspace, or one `fd prepare` has started writing."""
    return (path / PREPARE_CONFIG).is_file() or (path / PREPARE_PROGRESS).is_file()


def check_output_path(path: Path, kind: OutputKind, option: str = "--out") -> Path:
    """Raise FdInputError where writing `path` would damage a workspace: it lands on or inside
    a dataset table folder (samples, sweeps, gt_tracks, gt_boxes) or on the workspace's
    prepare.json; a folder output lands on a workspace root or on its detections/predictions
    folder; a file output names an existing folder. Symlinks are resolved first."""
    path = Path(path)
    real = path.resolve()
    for anc in (real, *real.parents):
        parent = anc.parent
        if anc.name in DATASET_TABLES and is_workspace_root(parent):
            raise FdInputError(f"{option} {path} lies in the table folder {anc.name}/ of "
                               f"workspace {parent}; choose another path")
    parent = real.parent
    if kind is OutputKind.FILE:
        if real.name == PREPARE_CONFIG and is_workspace_root(parent):
            raise FdInputError(f"{option} {path} would overwrite the record of workspace "
                               f"{parent}; choose another path")
        if real.is_dir():
            raise FdInputError(f"{option} {path} is a folder; give a file path")
    elif kind is OutputKind.FOLDER:
        if is_workspace_root(real):
            raise FdInputError(f"{option} {path} is a workspace root; give a folder inside it, "
                               "e.g. W/eval")
        if real.name in RESULT_TABLES and is_workspace_root(parent):
            raise FdInputError(f"{option} {path} is the {real.name} folder of workspace "
                               f"{parent}; give another folder")
    if real.exists() and kind is not OutputKind.FILE and not real.is_dir():
        raise FdInputError(f"{option} {path} is a file; give a folder")
    return path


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
        return read_json(path, "workspace record")

    @property
    def dataroot(self) -> Path:
        """The nuScenes dataroot the workspace was prepared from (lidar paths are relative to it)."""
        cfg = self.prepare_config()
        return Path(cfg.get("dataroot") or cfg["config"]["dataroot"])

    def missing_split(self, split: str, splits: Sequence[str]) -> str:
        """The message for a split the workspace has no sample of, with the `fd prepare` line
        that labels every scene by its split (from the workspace's own record)."""
        have = ", ".join(sorted(map(str, splits))) or "none"
        msg = f"split {split!r} has no samples in {self.root} (splits: {have})"
        try:
            cfg = self.prepare_config().get("config", {})
        except FdInputError:
            return msg
        if cfg.get("split"):
            return (f"{msg}: it was prepared with --split {cfg['split']}; prepare every split "
                    f"into it: `fd prepare --dataroot {cfg.get('dataroot')} --version "
                    f"{cfg.get('version')} --out {self.root} --overwrite` (no --split)")
        return (f"{msg}: its dataset defines no {split!r} split "
                "(<dataroot>/<version>/splits.json for a non-official version)")

    def require_dataset(self) -> None:
        self.prepare_config()
        for name in DATASET_TABLES:
            if not self.table_path(name).exists():
                raise FdInputError(f"workspace {self.root} lacks table {name}; rerun `fd prepare`")
