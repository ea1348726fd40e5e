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
  global frame (the devkit's LidarPointCloud / Box / points_in_box arithmetic repeated
  operation for operation, without importing the devkit; tests compare with the devkit itself);
  `num_radar_pts` = 0; `visibility` from occlusion of 15 sample points per box (see
  `lidar.SceneCaster.visibility`).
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
~26k points per sweep) is 3.9 GiB (512 KiB per sweep, tables 24 MiB). With `--workers 2` on 2
cores it takes ≈ 12 ms of CPU per sweep (≈ 165 sweeps/s on 2 dedicated cores; 58 s wall at load
≈ 4, more when others share the cores). Each worker casts with one open3d thread and one BLAS
thread (the matrices are tiny: more threads only oversubscribe the cores), the agents' scene
only with the rays that can reach an agent (`lidar.SceneCaster.agent_rays`), and encodes its
scene's table records itself (`writer.table_chunk`), so the tables are only joined at the end.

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
from queue import Empty

from pipeline.errors import FdInputError
from pipeline.io import to_jsonable, write_bytes_atomic, write_json_atomic
from pipeline.synth.config import PRESETS, LidarParams, MotionMix, MotionParams, SynthConfig
from pipeline.synth.writer import (
    SCENE_TABLES,
    TABLE_NAMES,
    dump_table,
    generate_scene,
    global_tables,
    join_chunks,
    scene_name,
    simulate_scene,
    table_chunk,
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
PART = "{:05d}.chunks.json"  # a finished scene in .tmp-<version>/.parts: its encoded tables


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


def _scene_part(config: SynthConfig, index: int, root: Path, tick) -> bytes:
    """Generate scene `index` → its part file: the JSON-encoded share of each scene table
    (`table_chunk`), record counts and stats. Encoding here keeps it parallel over workers."""
    # one ray-casting thread, in a worker or not: open3d's all-core casting of a sweep's
    # 32,000 rays was no faster here (3.48 vs 3.56 s a scene) and cost 18 % more CPU
    tables, stats = generate_scene(config, index, root, nthreads=1, tick=tick)
    part = {"chunks": {n: table_chunk(tables[n]) for n in SCENE_TABLES},
            "counts": {n: len(tables[n]) for n in SCENE_TABLES}, "stats": to_jsonable(stats)}
    return json.dumps(part).encode()


def _run_scene(config: SynthConfig, index: int, root: str):
    pending = [0]

    def tick(n):
        pending[0] += n
        if pending[0] >= 10 and _QUEUE is not None:
            _QUEUE.put(pending[0])
            pending[0] = 0

    part = _scene_part(config, index, Path(root), tick)
    if pending[0] and _QUEUE is not None:
        _QUEUE.put(pending[0])
    return index, part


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
    todo = [i for i in range(config.scenes) if not (parts / PART.format(i)).exists()]
    sweeps_total = config.scenes * config.n_sweeps

    def save(index: int, part: bytes):
        write_bytes_atomic(part, parts / PART.format(index))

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
                save(i, _scene_part(config, i, tmp, lambda n: bar.advance(task, n)))
        else:
            ctx = get_context("spawn")
            queue = ctx.Queue()  # progress ticks; inherited by the workers at spawn
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                     initializer=_init_worker, initargs=(queue,)) as pool:
                futures = {pool.submit(_run_scene, config, i, str(tmp)) for i in todo}
                while futures:
                    done, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                    try:
                        while True:
                            bar.advance(task, queue.get_nowait())
                    except Empty:
                        pass
                    for f in done:
                        save(*f.result())
                bar.update(task, completed=sweeps_total)
    summary = _finalize(config, out, tmp, overwrite, time.perf_counter() - start, workers)
    return summary


def _finalize(config: SynthConfig, out: Path, tmp: Path, overwrite: bool, seconds: float,
              workers: int) -> SynthSummary:
    files = {name: dump_table(records) for name, records in global_tables(config).items()}
    chunks = {name: [] for name in SCENE_TABLES}
    counts = dict.fromkeys(SCENE_TABLES, 0)
    n_points = n_bytes = 0
    for i in range(config.scenes):
        part = json.loads((tmp / ".parts" / PART.format(i)).read_text())
        for name in SCENE_TABLES:
            chunks[name].append(part["chunks"][name])
            counts[name] += part["counts"][name]
        n_points += part["stats"]["points"]
        n_bytes += part["stats"]["bytes"]
    files.update({name: join_chunks(chunks[name]) for name in SCENE_TABLES})
    assert set(files) == set(TABLE_NAMES)
    summary = SynthSummary(
        dataroot=out, version=config.version, scenes=config.scenes,
        sweeps=counts["sample_data"], keyframes=counts["sample"],
        annotations=counts["sample_annotation"], instances=counts["instance"],
        points=n_points, bytes=n_bytes, seconds=seconds, workers=workers)
    staged = tmp / config.version
    staged.mkdir(exist_ok=True)
    for name in TABLE_NAMES:
        write_bytes_atomic(files[name], staged / f"{name}.json")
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
