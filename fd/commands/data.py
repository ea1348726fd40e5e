"""`fd synth` and `fd prepare`: datasets → the workspace tables."""

from __future__ import annotations

import shutil
from pathlib import Path

import typer

from fd import terminal
from fd.options import SEED_MAX, WORKERS_MAX, csv_list, output
from pipeline.classes import CLASSES
from pipeline.errors import FdInputError
from pipeline.synth import synthesize
from pipeline.synth.config import LidarParams, MotionMix, SynthConfig, estimate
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
    val_fraction: float = typer.Option(
        0.2, "--val-fraction", min=0.0, max=1.0,
        help="Share of the scenes (the last ⌈share · scenes⌉) in the val split; 1 = an "
             "evaluation-only world (docs/results/uncertainty.md: how many val scenes a "
             "comparison needs)."),
    workers: int = typer.Option(1, min=1, max=WORKERS_MAX,
                                help="Parallel scene workers (processes)."),
    overwrite: bool = typer.Option(False, help="Replace an existing dataset of this version."),
    preview: Path = typer.Option(None, help="Only draw a bird's-eye view PNG of scene 0's middle keyframe to this path."),  # noqa: B008
    dry_run: bool = typer.Option(False, "--dry-run",
                                 help="Print the size and time it would take; write nothing."),
) -> None:
    """Write a simulated nuScenes-format LiDAR world."""
    config = SynthConfig(scenes=scenes, duration_s=duration_s, seed=seed, version=version,
                         motion_mix=motion_mix, val_fraction=val_fraction,
                         lidar=LidarParams(beams=beams, azimuth_steps=azimuth_steps))
    console = terminal.console()
    if preview is not None:
        from pipeline.synth.preview import render_preview  # loads open3d: only when drawing

        if preview.suffix.lower() != ".png":
            raise FdInputError(f"--preview must name a .png file, got {preview}")
        render_preview(config, output(preview, OutputKind.FILE, "--preview"))
        console.print(f"preview written to {preview}")
        return
    if out is None and not dry_run:
        raise FdInputError("--out is required (or --preview PNG, or --dry-run)")
    console.print(synth_plan(config, workers, out), markup=False, highlight=False)
    if dry_run:
        return
    s = synthesize(config, output(out, OutputKind.FOLDER), workers=workers, overwrite=overwrite)
    terminal.print_pairs(
        console, f"fd synth → {s.dataroot} ({s.version}, {config.motion_mix.value})",
        [("scenes", str(s.scenes)), ("sweeps", str(s.sweeps)), ("keyframes", str(s.keyframes)),
         ("annotations", str(s.annotations)), ("instances", str(s.instances)),
         ("points / sweep", f"{s.points / max(s.sweeps, 1):.0f}"),
         ("point files", f"{s.bytes / 2**20:.0f} MiB"),
         ("time", f"{s.seconds:.1f} s ({s.sweeps_per_s:.0f} sweeps/s, {s.workers} workers)")])


def _size(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def synth_plan(config: SynthConfig, workers: int, out: Path | None) -> str:
    """One line: what `fd synth` is about to write (`pipeline.synth.config.estimate`) and,
    where `out` (or its nearest existing parent) is, the free disk there."""
    e = estimate(config, workers)
    free = ""
    if out is not None:
        probe = Path(out).resolve()
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        free = f", {_size(shutil.disk_usage(probe).free)} free there"
    where = f" to {out}" if out is not None else ""
    return (f"fd synth: {config.scenes} scenes × {config.duration_s:g} s = {e.sweeps} sweeps, "
            f"about {_size(e.bytes)}{where}{free}; about {_duration(e.seconds)} on {workers} idle "
            f"core{'s' if workers > 1 else ''} (--scenes / --duration-s scale both)")


def prepare_command(
    dataroot: Path = typer.Option(..., help="nuScenes dataroot (folder holding <version>/, samples/, sweeps/)."),
    version: str = typer.Option(..., help="Dataset version, e.g. v1.0-trainval, v1.0-mini, v1.0-synth."),
    out: Path = typer.Option(..., help="Workspace folder to write the tables into."),
    split: str = typer.Option(None, help="Split name (official: train/val/test/mini_train/mini_val; else from <version>/splits.json). Default: all scenes."),
    scenes: str = typer.Option(None, help="Comma-separated scene names to restrict to."),
    nsweeps: int = typer.Option(10, min=1, max=50,
                                help="LiDAR sweeps per keyframe, keyframe included."),
    classes: str = typer.Option(",".join(CLASSES), help="Comma-separated classes."),
    allow_missing_sweeps: bool = typer.Option(False, help="Record the sweeps that exist instead of failing on missing files."),
    workers: int = typer.Option(1, min=1, max=WORKERS_MAX, help="Parallel writer threads."),
    overwrite: bool = typer.Option(False, help="Rebuild every scene, replacing existing tables."),
) -> None:
    """nuScenes (real or simulated) → Parquet tables with motion subclasses."""
    from pipeline.prepare import prepare_workspace

    result = prepare_workspace(dataroot, version, output(out, OutputKind.WORKSPACE), split=split,
                               scenes=csv_list(scenes, "--scenes") if scenes else None,
                               nsweeps=nsweeps, classes=csv_list(classes, "--classes"),
                               allow_missing_sweeps=allow_missing_sweeps, workers=workers,
                               overwrite=overwrite)
    console = terminal.console()
    terminal.print_table(console, f"fd prepare → {result.out}", ["table", "rows"],
                         [[name, str(n)] for name, n in result.counts.items()], right=["rows"])
    console.print(f"scenes: {result.scenes} ({result.scenes_skipped} already done), "
                  f"missing sweep files: {result.missing_sweeps}")
