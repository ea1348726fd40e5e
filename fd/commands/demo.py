"""`fd demo` command (fd.demo, which loads the reports and the simulator, is imported when
it runs: every other fd command, a grid's stage jobs among them, starts without it)."""

from __future__ import annotations

from pathlib import Path

import typer

from fd.options import SEED_MAX, WORKERS_MAX, output
from fd.terminal import console as make_console
from pipeline.workspace import OutputKind


def demo_command(
    out: Path = typer.Option(Path("ws/demo"), help="Workspace folder for every stage's output."),
    scenes: int = typer.Option(20, min=1, max=10_000, help="Scenes of the simulated world."),
    duration_s: float = typer.Option(20.0, min=1.0, max=3600.0, help="Seconds per scene."),
    seed: int = typer.Option(0, min=0, max=SEED_MAX,
                             help="Seed of the world and the simulated detector."),
    workers: int = typer.Option(2, min=1, max=WORKERS_MAX,
                                help="Parallel workers for synth and prepare."),
) -> None:
    """Main job: synth → prepare → simulated detector → baselines → evaluate → report."""
    from fd.demo import DemoConfig, print_summary, run_demo

    console = make_console()
    result = run_demo(DemoConfig(out=output(out, OutputKind.WORKSPACE), scenes=scenes,
                                 duration_s=duration_s, seed=seed,
                                 workers=workers), console)
    print_summary(result, console)
