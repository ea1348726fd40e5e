"""`fd synth` command."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from pipeline.synth.config import LidarParams, MotionMix, SynthConfig


def synth_command(
    out: Path = typer.Option(None, help="Dataroot to write (gets <version>/, samples/, sweeps/, maps/)."),  # noqa: B008
    scenes: int = typer.Option(20, help="Number of scenes."),
    duration_s: float = typer.Option(20.0, help="Scene length in seconds (keyframes every 0.5 s)."),
    seed: int = typer.Option(0, help="Random seed: same seed, same bytes."),
    version: str = typer.Option("v1.0-synth", help="Dataset version (table folder name)."),
    beams: int = typer.Option(32, help="LiDAR beams (elevation −30° … +10°)."),
    azimuth_steps: int = typer.Option(1000, help="LiDAR rays per beam per revolution."),
    motion_mix: MotionMix = typer.Option(MotionMix.DEFAULT, help="Behaviour mix: default (nuScenes-like) or multimodal."),  # noqa: B008
    workers: int = typer.Option(1, help="Parallel scene workers (processes)."),
    overwrite: bool = typer.Option(False, help="Replace an existing dataset of this version."),
    preview: Path = typer.Option(None, help="Only draw a bird's-eye view PNG of scene 0's middle keyframe to this path."),  # noqa: B008
) -> None:
    """Write a simulated nuScenes-format LiDAR world."""
    from pipeline.errors import FdInputError

    config = SynthConfig(scenes=scenes, duration_s=duration_s, seed=seed, version=version,
                         motion_mix=motion_mix,
                         lidar=LidarParams(beams=beams, azimuth_steps=azimuth_steps))
    console = Console()
    if preview is not None:
        from pipeline.synth.preview import render_preview

        if preview.suffix.lower() != ".png":
            raise FdInputError(f"--preview must name a .png file, got {preview}")
        render_preview(config, preview)
        console.print(f"preview written to {preview}")
        return
    if out is None:
        raise FdInputError("--out is required (or --preview PNG)")
    from pipeline.synth import synthesize

    s = synthesize(config, out, workers=workers, overwrite=overwrite)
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
