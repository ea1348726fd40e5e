"""`fd demo` command."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from fd.demo import DemoConfig, print_summary, run_demo


def demo_command(
    out: Path = typer.Option(Path("ws/demo"), help="Workspace folder for every stage's output."),
    scenes: int = typer.Option(20, help="Scenes of the simulated world."),
    duration_s: float = typer.Option(20.0, help="Seconds per scene."),
    seed: int = typer.Option(0, help="Seed of the world and the simulated detector."),
    workers: int = typer.Option(2, help="Parallel workers for synth and prepare."),
) -> None:
    """Main job: synth → prepare → simulated detector → baselines → evaluate → report."""
    console = Console()
    result = run_demo(DemoConfig(out=out, scenes=scenes, duration_s=duration_s, seed=seed,
                                 workers=workers), console)
    print_summary(result, console)
