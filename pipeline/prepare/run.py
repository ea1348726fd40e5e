"""`fd prepare`'s driver: validate, build, write each scene atomically, resume, final check."""

from __future__ import annotations

import itertools
import json
import shutil
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import __version__
from pipeline.errors import FdInputError
from pipeline.io import check_writable_dir, read_table, write_json_atomic, write_parquet_atomic
from pipeline.prepare.config import (
    OFFICIAL_VERSIONS,
    PROGRESS_FILE,
    SPLITS_FILE,
    PrepareConfig,
    PrepareResult,
    load_nuscenes,
    resolve_scenes,
    split_definition,
    validate_paths,
)
from pipeline.prepare.tables import Tables, build_tables
from pipeline.schemas import ObjectClass
from pipeline.workspace import DATASET_TABLES, PREPARE_CONFIG


def _scene_done(out: Path, scene: str) -> bool:
    """Every table file of `scene` is there and its Parquet footer parses: a file truncated
    or damaged after it was written makes the scene be rebuilt."""
    for t in DATASET_TABLES:
        try:
            pq.read_metadata(out / t / f"{scene}.parquet")
        except (OSError, pa.ArrowException, ValueError):
            return False
    return True


def prepare_workspace(dataroot: Path | str, version: str, out: Path | str, *,
                      split: str | None = None, scenes: list[str] | tuple[str, ...] | None = None,
                      nsweeps: int = 10, classes: list[str] | tuple[str, ...] = ("car", "pedestrian"),
                      allow_missing_sweeps: bool = False, workers: int = 1,
                      overwrite: bool = False, progress: bool = True, nusc=None) -> PrepareResult:
    """Convert a nuScenes dataroot into the fd tables under `out`. Mirrors `fd prepare`.

    Returns the table paths and row counts. Raises FdInputError on bad input (nothing written).
    """
    try:
        cls = tuple(ObjectClass(c) for c in classes)
    except ValueError as exc:
        raise FdInputError(f"unknown class in {','.join(classes)}; known: "
                           f"{', '.join(c.value for c in ObjectClass)}") from exc
    config = PrepareConfig(Path(dataroot).resolve(), version, Path(out), split,
                           tuple(scenes) if scenes else None, nsweeps, cls,
                           allow_missing_sweeps, max(1, workers), overwrite)
    validate_paths(config)
    if nusc is None:
        nusc = load_nuscenes(config.dataroot, version)
    splits = split_definition(nusc, config.dataroot, version)
    scene_recs, label, warnings = resolve_scenes(nusc, splits, config)
    names = [s["name"] for s in scene_recs]
    fingerprint = config.fingerprint(names)

    out_dir = Path(config.out)
    prior = _prior_fingerprint(out_dir)
    if prior is not None and prior != fingerprint and not overwrite:
        raise FdInputError(f"{out_dir} holds tables prepared with other settings; "
                           "use --overwrite to replace them or choose another --out")
    todo = [s for s in scene_recs if overwrite or prior != fingerprint or
            not _scene_done(out_dir, s["name"])]
    # Build (and so validate: missing files) before anything is written.
    tables = build_tables(nusc, todo, label, config) if todo else None

    check_writable_dir(out_dir)
    created = not out_dir.exists()
    try:
        if overwrite:
            for t in DATASET_TABLES:
                shutil.rmtree(out_dir / t, ignore_errors=True)
            (out_dir / PREPARE_CONFIG).unlink(missing_ok=True)
        write_json_atomic({"fingerprint": fingerprint, "config": config}, out_dir / PROGRESS_FILE)
        for t in DATASET_TABLES:
            (out_dir / t).mkdir(parents=True, exist_ok=True)
        if tables is not None:
            _write_scenes(out_dir, tables, [s["name"] for s in todo], config.workers, progress)
    except OSError:
        # A write the system refused (full disk): a folder this run created and in which no
        # scene finished goes again; finished scenes stay for the rerun to resume from.
        if created and not any((out_dir / "samples").glob("*.parquet")):
            shutil.rmtree(out_dir, ignore_errors=True)
        raise

    counts, missing_total = _final_check(out_dir, nusc, scene_recs)
    for w in warnings:
        print(f"fd prepare: warning: {w}", file=sys.stderr)
    record = {
        "fingerprint": fingerprint, "dataroot": str(config.dataroot), "version": version,
        "config": config, "scenes": names,
        "split_definition": "nuscenes-devkit create_splits_scenes" if version in OFFICIAL_VERSIONS
        else f"{version}/{SPLITS_FILE}",
        "counts": counts, "missing_sweeps": missing_total, "warnings": list(warnings),
        "fd_version": __version__,
    }
    write_json_atomic(record, out_dir / PREPARE_CONFIG)
    (out_dir / PROGRESS_FILE).unlink(missing_ok=True)
    return PrepareResult(out_dir, {t: out_dir / t for t in DATASET_TABLES}, counts, len(names),
                         len(scene_recs) - len(todo), missing_total, tuple(warnings))


def _prior_fingerprint(out: Path) -> str | None:
    for name in (PROGRESS_FILE, PREPARE_CONFIG):
        path = out / name
        if path.exists():
            try:
                return json.loads(path.read_text())["fingerprint"]
            except (ValueError, KeyError, TypeError, RecursionError):
                return None
    if any((out / t).is_dir() and any((out / t).glob("*.parquet")) for t in DATASET_TABLES):
        return "unknown"
    return None


def _write_scenes(out: Path, tables: Tables, names: list[str], workers: int,
                  progress: bool) -> None:
    groups = {
        "samples": (tables.samples, tables.sample_scene),
        "sweeps": (tables.sweeps, tables.sweep_scene),
        "gt_tracks": (tables.gt_tracks, tables.track_scene),
        "gt_boxes": (tables.gt_boxes, tables.box_scene),
    }
    slices = {t: _scene_slices(scene) for t, (_, scene) in groups.items()}

    def write(name: str) -> None:
        # samples last: its file marks the scene as started-and-finished for readers
        for t in ("sweeps", "gt_boxes", "gt_tracks", "samples"):
            tbl, _ = groups[t]
            start, stop = slices[t].get(name, (0, 0))
            write_parquet_atomic(tbl.slice(start, stop - start), out / t / f"{name}.parquet")

    from rich.progress import Progress

    with Progress(disable=not progress, transient=False) as bar:
        task = bar.add_task("fd prepare: writing scenes", total=len(names))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for _ in pool.map(write, names):
                bar.advance(task)


def _scene_slices(scene: np.ndarray) -> dict[str, tuple[int, int]]:
    """Rows of each table are grouped by scene (sorted build order): name → (start, stop)."""
    if scene.shape[0] == 0:
        return {}
    change = np.flatnonzero(np.r_[True, scene[1:] != scene[:-1], True])
    out = {}
    for a, b in itertools.pairwise(change):
        name = scene[a]
        if name in out:
            raise AssertionError(f"rows of scene {name} are not contiguous")
        out[name] = (int(a), int(b))
    return out


def _final_check(out: Path, nusc, scene_recs: list[dict]) -> tuple[dict[str, int], int]:
    """Every sample of every requested scene is present exactly once; returns row counts
    (from the Parquet footers) and the number of missing sweep files."""
    counts: dict[str, int] = {}
    expected: set[str] = set()
    for s in scene_recs:
        expected.update(_scene_sample_tokens(nusc, s))
    for t in DATASET_TABLES:
        files = [out / t / f"{s['name']}.parquet" for s in scene_recs]
        lost = [f for f in files if not f.exists()]
        if lost:
            raise FdInputError(f"final check failed: {lost[0]} is missing")
        counts[t] = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    got, missing = [], 0
    for f in (out / "samples" / f"{s['name']}.parquet" for s in scene_recs):
        tbl = read_table(f, "samples", columns=["sample_token", "num_missing_sweeps"])
        got.extend(tbl.column("sample_token").to_pylist())
        missing += int(np.asarray(tbl.column("num_missing_sweeps")).sum())
    if len(got) != len(set(got)) or set(got) != expected:
        raise FdInputError(f"final check failed: samples hold {len(set(got))} of "
                           f"{len(expected)} expected sample tokens")
    return counts, missing


def _scene_sample_tokens(nusc, scene: dict) -> list[str]:
    tokens, tok = [], scene["first_sample_token"]
    while tok:
        tokens.append(tok)
        tok = nusc.get("sample", tok)["next"]
    return tokens

