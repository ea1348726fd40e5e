"""`fd synth` and `fd prepare`: datasets → the workspace tables."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from fd.options import SEED_MAX, WORKERS_MAX, csv_list, output
from pipeline.errors import FdInputError
from pipeline.prepare import prepare_workspace
from pipeline.synth import synthesize
from pipeline.synth.config import LidarParams, MotionMix, SynthConfig
from pipeline.workspace import OutputKind


def synth_command(
    out: Path = typer.Option(None, help="Dataroot to write (gets <version>/, samples/, sweeps/, maps/)."),  # noqa: B008
    scenes: int = typer.Option(20, min=1, max=10_000, help="Number of scenes."),
    duration_s: float = typer.Option(20.0, min=1.0, max=3600.0,
                                     help="Scene length in seconds (keyframes every 0.5 s)."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX, help="Random seed: same seed, same bytes."),
    version: str = typer.Option("v1.0-synth", help="Dataset version (table folder name)."),
    beams: int = typer.Option(32, min=1, max=256, help="LiDAR beams (elevation −30° … +10°)."),
    azimuth_steps: int = typer.Option(1000, min=1, max=10_000,
                                      help="LiDAR rays per beam per revolution."),
    motion_mix: MotionMix = typer.Option(MotionMix.DEFAULT, help="Behaviour mix: default (nuScenes-like) or multimodal."),  # noqa: B008
    workers: int = typer.Option(1, min=1, max=WORKERS_MAX,
                                help="Parallel scene workers (processes)."),
    overwrite: bool = typer.Option(False, help="Replace an existing dataset of this version."),
    preview: Path = typer.Option(None, help="Only draw a bird's-eye view PNG of scene 0's middle keyframe to this path."),  # noqa: B008
) -> None:
    """Write a simulated nuScenes-format LiDAR world."""
    config = SynthConfig(scenes=scenes, duration_s=duration_s, seed=seed, version=version,
                         motion_mix=motion_mix,
                         lidar=LidarParams(beams=beams, azimuth_steps=azimuth_steps))
    console = Console()
    if preview is not None:
        from pipeline.synth.preview import render_preview  # loads open3d: only when drawing

        if preview.suffix.lower() != ".png":
            raise FdInputError(f"--preview must name a .png file, got {preview}")
        render_preview(config, output(preview, OutputKind.FILE, "--preview"))
        console.print(f"preview written to {preview}")
        return
    if out is None:
        raise FdInputError("--out is required (or --preview PNG)")
    s = synthesize(config, output(out, OutputKind.FOLDER), workers=workers, overwrite=overwrite)
    table = Table(title=f"fd synth → {s.dataroot} ({s.version}, {config.motion_mix.value})")
    table.add_column("item")
    table.add_column("value", justify="right")
    for name, value in [("scenes", s.scenes), ("sweeps", s.sweeps), ("keyframes", s.keyframes),
                        ("annotations", s.annotations), ("instances", s.instances),
                        ("points / sweep", f"{s.points / max(s.sweeps, 1):.0f}"),
                        ("point files", f"{s.bytes / 2**20:.0f} MiB"),
                        ("time", f"{s.seconds:.1f} s ({s.sweeps_per_s:.0f} sweeps/s, {s.workers} workers)")]:
        table.add_row(name, str(value))
    console.print(table)


def prepare_command(
    dataroot: Path = typer.Option(..., help="nuScenes dataroot (folder holding <version>/, samples/, sweeps/)."),
    version: str = typer.Option(..., help="Dataset version, e.g. v1.0-trainval, v1.0-mini, v1.0-synth."),
    out: Path = typer.Option(..., help="Workspace folder to write the tables into."),
    split: str = typer.Option(None, help="Split name (official: train/val/test/mini_train/mini_val; else from <version>/splits.json). Default: all scenes."),
    scenes: str = typer.Option(None, help="Comma-separated scene names to restrict to."),
    nsweeps: int = typer.Option(10, min=1, max=50,
                                help="LiDAR sweeps per keyframe, keyframe included."),
    classes: str = typer.Option("car,pedestrian", help="Comma-separated classes."),
    allow_missing_sweeps: bool = typer.Option(False, help="Record the sweeps that exist instead of failing on missing files."),
    workers: int = typer.Option(1, min=1, max=WORKERS_MAX, help="Parallel writer threads."),
    overwrite: bool = typer.Option(False, help="Rebuild every scene, replacing existing tables."),
) -> None:
    """nuScenes (real or simulated) → Parquet tables with motion subclasses."""
    result = prepare_workspace(dataroot, version, output(out, OutputKind.WORKSPACE), split=split,
                               scenes=csv_list(scenes, "--scenes") if scenes else None,
                               nsweeps=nsweeps, classes=csv_list(classes, "--classes"),
                               allow_missing_sweeps=allow_missing_sweeps, workers=workers,
                               overwrite=overwrite)
    console = Console()
    table = Table(title=f"fd prepare → {result.out}")
    table.add_column("table")
    table.add_column("rows", justify="right")
    for name, n in result.counts.items():
        table.add_row(name, str(n))
    console.print(table)
    console.print(f"scenes: {result.scenes} ({result.scenes_skipped} already done), "
                  f"missing sweep files: {result.missing_sweeps}")
