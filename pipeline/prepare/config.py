"""`fd prepare`'s settings and inputs: the resolved config, the result, path checks, the devkit
loader, split definitions and the scenes a run covers."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import FdInputError
from pipeline.schemas import ObjectClass

OFFICIAL_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
OFFICIAL_SPLITS = {
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-trainval": ("train", "val", "train_detect", "train_track"),
    "v1.0-test": ("test",),
}
SPLITS_FILE = "splits.json"
PROGRESS_FILE = ".prepare-progress.json"
LIDAR = "LIDAR_TOP"


@dataclass(frozen=True)
class PrepareConfig:
    """Resolved settings of one `fd prepare` run."""

    dataroot: Path
    version: str
    out: Path
    split: str | None = None  # None: every scene of the version
    scenes: tuple[str, ...] | None = None  # restrict to these scene names
    nsweeps: int = 10  # keyframe included
    classes: tuple[ObjectClass, ...] = (ObjectClass.CAR, ObjectClass.PEDESTRIAN)
    allow_missing_sweeps: bool = False
    workers: int = 1
    overwrite: bool = False

    def fingerprint(self, scene_names: list[str]) -> str:
        """Hash of everything that shapes the tables (not out, workers, overwrite)."""
        key = json.dumps({
            "dataroot": str(Path(self.dataroot).resolve()), "version": self.version,
            "scenes": sorted(scene_names), "nsweeps": self.nsweeps,
            "classes": [c.value for c in self.classes],
            "allow_missing_sweeps": self.allow_missing_sweeps,
        }, sort_keys=True)
        return hashlib.sha1(key.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class PrepareResult:
    out: Path
    tables: dict[str, Path]
    counts: dict[str, int]  # rows per table
    scenes: int
    scenes_skipped: int  # already finished before this run
    missing_sweeps: int
    warnings: tuple[str, ...] = field(default=())


def validate_paths(config: PrepareConfig) -> None:
    root = Path(config.dataroot)
    if not root.is_dir():
        raise FdInputError(f"dataroot not found: {root}")
    if not (root / config.version).is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").exists())
        raise FdInputError(f"unknown version {config.version!r} in {root} "
                           f"(found: {', '.join(found) or 'none'})")
    if config.nsweeps < 1:
        raise FdInputError(f"--nsweeps must be ≥ 1, got {config.nsweeps}")
    out = Path(config.out)
    probe = out
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not _writable(probe):
        raise FdInputError(f"output folder is not writable: {out}")


def _writable(path: Path) -> bool:
    return os.access(path, os.W_OK | os.X_OK)


def load_nuscenes(dataroot: Path, version: str):
    """NuScenes(version, dataroot) with devkit errors turned into FdInputError."""
    from nuscenes.nuscenes import NuScenes

    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, FileNotFoundError, KeyError, json.JSONDecodeError) as exc:
        raise FdInputError(f"nuscenes-devkit cannot load {version} from {dataroot}: {exc}") from exc


def split_definition(nusc, dataroot: Path, version: str) -> dict[str, list[str]]:
    """Split name → scene names, from the devkit (official versions) or `<version>/splits.json`."""
    if version in OFFICIAL_VERSIONS:
        from nuscenes.utils.splits import create_splits_scenes

        all_splits = create_splits_scenes()
        return {name: list(all_splits[name]) for name in OFFICIAL_SPLITS[version]}
    path = Path(dataroot) / version / SPLITS_FILE
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FdInputError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise FdInputError(f"{path}: expected an object mapping split name → list of scene names")
    return {str(k): [str(s) for s in v] for k, v in data.items()}


def resolve_scenes(nusc, splits: dict[str, list[str]], config: PrepareConfig
                   ) -> tuple[list[dict], dict[str, str], list[str]]:
    """Scene records to prepare, scene name → split label, and warnings."""
    by_name = {s["name"]: s for s in nusc.scene}
    warnings: list[str] = []
    if config.split is not None:
        if config.split not in splits:
            known = ", ".join(splits) or f"none (no {SPLITS_FILE} in the dataset)"
            raise FdInputError(f"unknown split {config.split!r} for {config.version}; known: {known}")
        names = [n for n in splits[config.split] if n in by_name]
        absent = len(splits[config.split]) - len(names)
        if absent:
            warnings.append(f"{absent} scene(s) of split {config.split} are not in this dataset")
        if not names:
            raise FdInputError(f"split {config.split!r} has no scene in this dataset")
    else:
        names = [s["name"] for s in nusc.scene]
    if config.scenes:
        unknown = [n for n in config.scenes if n not in by_name]
        if unknown:
            raise FdInputError(f"unknown scene(s): {', '.join(unknown[:5])}")
        outside = [n for n in config.scenes if n not in names]
        if outside:
            raise FdInputError(f"scene(s) not in split {config.split}: {', '.join(outside[:5])}")
        names = [n for n in names if n in set(config.scenes)]
    # label: the requested split, else the first defined split that holds the scene
    label: dict[str, str] = {}
    for name in names:
        if config.split is not None:
            label[name] = config.split
        else:
            label[name] = next((s for s, members in splits.items() if name in members), "")
    unlabelled = sum(1 for v in label.values() if v == "")
    if unlabelled:
        source = (f"{config.version}/{SPLITS_FILE} does not list them" if splits else
                  f"no {config.version}/{SPLITS_FILE} in the dataroot")
        warnings.append(f"{unlabelled} of {len(label)} scene(s) are in no split ({source}): "
                        "their samples get split '' and `--split train` / `val` will find none; "
                        f"write {SPLITS_FILE} as {{\"train\": [scene names], \"val\": [...]}}")
    return [by_name[n] for n in names], label, warnings

