"""`fd prepare` command."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table


def prepare_command(
    dataroot: Path = typer.Option(..., help="nuScenes dataroot (folder holding <version>/, samples/, sweeps/)."),
    version: str = typer.Option(..., help="Dataset version, e.g. v1.0-trainval, v1.0-mini, v1.0-synth."),
    out: Path = typer.Option(..., help="Workspace folder to write the tables into."),
    split: str = typer.Option(None, help="Split name (official: train/val/test/mini_train/mini_val; else from <version>/splits.json). Default: all scenes."),
    scenes: str = typer.Option(None, help="Comma-separated scene names to restrict to."),
    nsweeps: int = typer.Option(10, help="LiDAR sweeps per keyframe, keyframe included."),
    classes: str = typer.Option("car,pedestrian", help="Comma-separated classes."),
    allow_missing_sweeps: bool = typer.Option(False, help="Record the sweeps that exist instead of failing on missing files."),
    workers: int = typer.Option(1, help="Parallel writer threads."),
    overwrite: bool = typer.Option(False, help="Rebuild every scene, replacing existing tables."),
) -> None:
    """nuScenes (real or simulated) → Parquet tables with motion subclasses."""
    from pipeline.prepare import prepare_workspace

    result = prepare_workspace(dataroot, version, out, split=split,
                     scenes=[s for s in scenes.split(",") if s] if scenes else None,
                     nsweeps=nsweeps, classes=[c.strip() for c in classes.split(",") if c.strip()],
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
