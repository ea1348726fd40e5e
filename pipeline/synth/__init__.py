"""`fd synth`: a simulated nuScenes-format LiDAR world, the embedded default dataset.

`synthesize(SynthConfig(...), out)` writes a dataroot that loads unmodified with
`NuScenes(version=config.version, dataroot=out)`:

- out/<version>/*.json — the 13 nuScenes tables; out/<version>/splits.json — the split the
  dataset carries for `fd prepare`: the last ⌈val_fraction · scenes⌉ scenes are `val`, the rest
  `train` (default 20 scenes → 16 train / 4 val; one scene → train only);
  out/<version>/synth.json — the resolved config and a summary.
- out/samples/LIDAR_TOP/*.pcd.bin (keyframes, 2 Hz) and out/sweeps/LIDAR_TOP/*.pcd.bin (the
  other sweeps; 20 Hz in all): float32 (x, y, z, intensity 0–255, ring 0–31) in the sensor
  frame. out/maps/<token>.png — one drivable-area map (0.1 m/px) per log (= per scene).
- Frames: global = map frame, ground at z = 0; ego_pose z = 0, yaw only. LIDAR_TOP mounted at
  (0.943713, 0, 1.84023) m with nuScenes' rotation convention as a pure −90° yaw
  (sensor x = ego right, sensor y = ego forward), without nuScenes' ~1° tilt.
- Each sweep is ray-cast at its timestamp: motion during the 50 ms revolution is ignored.
- `num_lidar_pts` = nuscenes-devkit `points_in_box` count of the keyframe's points in the
  global frame (computed through the devkit itself); `num_radar_pts` = 0; `visibility` from
  occlusion of 15 sample points per box (see `lidar.SceneCaster.visibility`).
- Categories `vehicle.car`, `human.pedestrian.adult`; the 8 nuScenes attributes (cars:
  parked / moving / stopped, pedestrians: moving / standing); visibility tokens "1".."4".
- Motion mix (`MotionMix`, presets in `config.PRESETS`): `default` resembles nuScenes cars —
  over complete 3 s windows about 78 % static, 13 % linear, 9 % non-linear (within 70 m of the
  ego; 77 / 19 / 4 % of the cars `fd evaluate` scores in the default val split). Mostly parked,
  as in nuScenes (the paper's appendix counts 60 % static there): with this mix a forecaster
  that reports only stationary cars reaches 60 % recall, which is what the paper's Table 1
  gaming finding needs;
  `multimodal` about 21 % static, 33 % linear, 46 % non-linear, with turns at two thirds of the
  junctions and every car slowing through a junction whatever it then does, so the same
  history continues straight, left or right.

Size and speed (benchmarks/synth.py): the default world (20 scenes × 20 s, 8020 sweeps,
~26k points per sweep) is 3.9 GiB (511 KiB per sweep, tables 20 MiB).

Deterministic: scene i draws from `SeedSequence([seed, i, ·])` only, so files are byte-identical
for a seed whatever `workers`. Output is built in out/.tmp-<version>/ (resumable: finished
scenes are kept there) and moved into place at the end; the tables move last.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from pipeline.errors import FdInputError
from pipeline.io import to_jsonable, write_bytes_atomic, write_json_atomic
from pipeline.synth.config import PRESETS, LidarParams, MotionMix, MotionParams, SynthConfig
from pipeline.synth.writer import (
    SCENE_TABLES,
    TABLE_NAMES,
    SceneStats,
    dump_table,
    generate_scene,
    global_tables,
    scene_name,
    simulate_scene,
)

__all__ = [
    "PRESETS",
    "LidarParams",
    "MotionMix",
    "MotionParams",
    "SynthConfig",
    "SynthSummary",
    "simulate_scene",
    "splits_for",
    "synthesize",
]

SPLITS_FILE = "splits.json"
CONFIG_FILE = "synth.json"


@dataclass(frozen=True)
class SynthSummary:
    dataroot: Path
    version: str
    scenes: int
    sweeps: int
    keyframes: int
    annotations: int
    instances: int
    points: int
    bytes: int  # point files
    seconds: float
    workers: int

    @property
    def sweeps_per_s(self) -> float:
        return self.sweeps / max(self.seconds, 1e-9)


def splits_for(config: SynthConfig) -> dict[str, list[str]]:
    names = [scene_name(i) for i in range(config.scenes)]
    n_val = math.ceil(config.val_fraction * len(names)) if len(names) > 1 else 0
    return {"train": names[: len(names) - n_val], "val": names[len(names) - n_val:]}


def _validate(config: SynthConfig, workers: int) -> None:
    if config.scenes < 1:
        raise FdInputError(f"--scenes must be ≥ 1, got {config.scenes}")
    if config.duration_s < 3.5:
        raise FdInputError(f"--duration-s must be ≥ 3.5 s (one 3 s forecast window), got {config.duration_s}")
    if config.duration_s > 120:
        raise FdInputError(f"--duration-s must be ≤ 120 s, got {config.duration_s}")
    if not 1 <= config.lidar.beams <= 128 or not 8 <= config.lidar.azimuth_steps <= 8192:
        raise FdInputError("--beams must be in 1…128 and azimuth steps in 8…8192")
    if workers < 1:
        raise FdInputError(f"--workers must be ≥ 1, got {workers}")
    if not config.version or "/" in config.version or config.version.startswith("."):
        raise FdInputError(f"invalid --version {config.version!r}")


# worker-process state (spawned processes: open3d/TBB do not survive fork well)
_QUEUE = None


def _init_worker(queue) -> None:
    global _QUEUE
    _QUEUE = queue


def _run_scene(config: SynthConfig, index: int, root: str, nthreads: int):
    pending = [0]

    def tick(n):
        pending[0] += n
        if pending[0] >= 10 and _QUEUE is not None:
            _QUEUE.put(pending[0])
            pending[0] = 0

    tables, stats = generate_scene(config, index, Path(root), nthreads=nthreads, tick=tick)
    if pending[0] and _QUEUE is not None:
        _QUEUE.put(pending[0])
    return index, tables, stats


def synthesize(config: SynthConfig, out: Path, workers: int = 1, *, overwrite: bool = False,
               progress: bool = True) -> SynthSummary:
    """Write the simulated dataset `config` into dataroot `out` (see the module docstring).

    Raises FdInputError for bad options or when out/<version> exists and not `overwrite`.
    """
    _validate(config, workers)
    out = Path(out)
    final = out / config.version
    if final.exists() and not overwrite:
        raise FdInputError(f"{final} already exists; pass --overwrite to replace it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FdInputError(f"cannot create output folder {out}: {exc.strerror}") from exc
    tmp = out / f".tmp-{config.version}"
    parts = tmp / ".parts"
    cfg_json = json.dumps(to_jsonable(config), sort_keys=True)
    if tmp.exists() and not ((tmp / CONFIG_FILE).exists()
                             and (tmp / CONFIG_FILE).read_text() == cfg_json):
        shutil.rmtree(tmp)
    parts.mkdir(parents=True, exist_ok=True)
    (tmp / CONFIG_FILE).write_text(cfg_json)

    start = time.perf_counter()
    todo = [i for i in range(config.scenes) if not (parts / f"{i:05d}.json").exists()]
    sweeps_total = config.scenes * config.n_sweeps

    def save(index, tables, stats: SceneStats):
        payload = {"tables": tables, "stats": to_jsonable(stats)}
        write_bytes_atomic(json.dumps(payload).encode(), parts / f"{index:05d}.json")

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    bar = Progress(TextColumn("fd synth"), BarColumn(), MofNCompleteColumn(), TextColumn("sweeps"),
                   TimeRemainingColumn(), disable=not progress, transient=False)
    with bar:
        task = bar.add_task("sweeps", total=sweeps_total,
                            completed=(config.scenes - len(todo)) * config.n_sweeps)
        if workers == 1 or len(todo) <= 1:
            for i in todo:
                _, tables, stats = _run_scene_inline(config, i, tmp, lambda n: bar.advance(task, n))
                save(i, tables, stats)
        else:
            ctx = get_context("spawn")
            queue = ctx.Manager().Queue()
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                     initializer=_init_worker, initargs=(queue,)) as pool:
                futures = {pool.submit(_run_scene, config, i, str(tmp), 1) for i in todo}
                while futures:
                    done, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                    while not queue.empty():
                        bar.advance(task, queue.get())
                    for f in done:
                        i, tables, stats = f.result()
                        save(i, tables, stats)
                bar.update(task, completed=sweeps_total)
    summary = _finalize(config, out, tmp, overwrite, time.perf_counter() - start, workers)
    return summary


def _run_scene_inline(config, index, tmp, tick):
    tables, stats = generate_scene(config, index, tmp, nthreads=0, tick=tick)
    return index, tables, stats


def _finalize(config: SynthConfig, out: Path, tmp: Path, overwrite: bool, seconds: float,
              workers: int) -> SynthSummary:
    tables = global_tables(config)
    for name in SCENE_TABLES:
        tables[name] = []
    n_points = n_bytes = 0
    for i in range(config.scenes):
        payload = json.loads((tmp / ".parts" / f"{i:05d}.json").read_text())
        for name in SCENE_TABLES:
            tables[name] += payload["tables"][name]
        n_points += payload["stats"]["points"]
        n_bytes += payload["stats"]["bytes"]
    assert set(tables) == set(TABLE_NAMES)
    summary = SynthSummary(
        dataroot=out, version=config.version, scenes=config.scenes,
        sweeps=len(tables["sample_data"]), keyframes=len(tables["sample"]),
        annotations=len(tables["sample_annotation"]), instances=len(tables["instance"]),
        points=n_points, bytes=n_bytes, seconds=seconds, workers=workers)
    staged = tmp / config.version
    staged.mkdir(exist_ok=True)
    for name in TABLE_NAMES:
        write_bytes_atomic(dump_table(tables[name]), staged / f"{name}.json")
    write_json_atomic(splits_for(config), staged / SPLITS_FILE)
    record = {"config": config, "summary": {k: v for k, v in to_jsonable(summary).items()
                                            if k not in ("dataroot", "seconds", "workers")}}
    write_json_atomic(record, staged / CONFIG_FILE)

    final = out / config.version
    if final.exists():
        if not overwrite:
            raise FdInputError(f"{final} already exists; pass --overwrite to replace it")
        _remove_dataset(out, final)
    for sub in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP", "maps"):
        src = tmp / sub
        if not src.is_dir():
            continue
        (out / sub).mkdir(parents=True, exist_ok=True)
        for f in sorted(src.iterdir()):
            os.replace(f, out / sub / f.name)
    os.replace(staged, final)  # the tables appear last: the dataset exists only when complete
    shutil.rmtree(tmp)
    return summary


def _remove_dataset(out: Path, final: Path) -> None:
    """Delete a previous dataset of this version: the files its tables list, then the tables."""
    for table, key in (("sample_data", "filename"), ("map", "filename")):
        path = final / f"{table}.json"
        if path.exists():
            for rec in json.loads(path.read_text()):
                (out / rec[key]).unlink(missing_ok=True)
    shutil.rmtree(final)
