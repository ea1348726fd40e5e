"""`fd train` and `fd infer`: the learned models (futuredet package).

`futuredet.train` / `futuredet.infer` load torch; they are imported when the command runs so
that `fd --help` and the other commands start without it."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from fd.options import DEVICE_HELP, EXIT_INTERRUPTED, output
from fd.options import device as parse_device
from futuredet.config import Method, Preset, apply_overrides, make_config
from pipeline.workspace import OutputKind

_console = Console()


def train_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace (fd prepare / fd synth)."),
    out: Path = typer.Option(..., "--out", help="Run folder (config, checkpoints, train_log)."),
    config: Method = typer.Option(Method.DETECTOR, "--config", help="Method to train."),
    preset: Preset = typer.Option(Preset.CPU, "--preset", help="Scale: cpu (default) or nuscenes."),
    set_: list[str] | None = typer.Option(None, "--set",
                                             help="Config override key=value (repeatable)."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, max=10_000,
                                      help="Epochs (overrides train.epochs)."),
    max_steps: int | None = typer.Option(None, "--max-steps", min=1, max=10**9,
                                            help="Stop after this many optimizer steps in total."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly."),
    device: str | None = typer.Option(None, "--device", help=DEVICE_HELP),
) -> None:
    """Train a detector / FutureDet / FaF* model. Ctrl-C saves a checkpoint, exit code 130."""
    device = parse_device(device)
    output(out, OutputKind.FOLDER)
    from futuredet.train import train

    cfg = None
    if not resume or set_ or epochs is not None:
        overrides = list(set_ or []) + ([f"train.epochs={epochs}"] if epochs is not None else [])
        cfg = apply_overrides(make_config(config, preset), overrides)
    r = train(cfg, data, out, resume=resume, max_steps=max_steps, device=device)
    t = Table(title=f"fd train → {r.run}", show_header=False)
    t.add_row("epochs done", str(r.epochs_done))
    t.add_row("optimizer steps", str(r.global_step))
    t.add_row("last loss", f"{r.last_loss:.4f}")
    t.add_row("samples / s", f"{r.samples_per_s:.2f}")
    t.add_row("data loading share", f"{100 * r.data_share:.1f} %")
    for k, v in r.val.items():
        t.add_row(f"val {k}", "– (validation failed)" if v is None else f"{v:.4f}")
    if r.interrupted:
        t.add_row("status", "[yellow]interrupted — resumable with --resume[/yellow]")
    _console.print(t)
    if r.interrupted:  # scripts must not carry on as if training had finished
        raise typer.Exit(EXIT_INTERRUPTED)


def infer_command(
    run: Path = typer.Option(..., "--run", help="Training run folder (fd train --out)."),
    data: Path = typer.Option(..., "--data", help="Prepared workspace."),
    out: Path | None = typer.Option(None, "--out",
                                       help="Output .parquet file or folder (default: "
                                            "DATA/detections|predictions/<method>.parquet)."),
    split: str | None = typer.Option("val", "--split", help="Split to run on ('all' = every sample)."),
    method: str | None = typer.Option(None, "--method", help="Method name (default: run folder name)."),
    batch_size: int = typer.Option(2, "--batch-size", min=1, max=256,
                                   help="Frames per forward pass."),
    device: str | None = typer.Option(None, "--device", help=DEVICE_HELP),
    set_: list[str] | None = typer.Option(None, "--set",
                                             help="Inference override key=value, e.g. nsweeps=1."),
) -> None:
    """Run a trained model → detections (detector) or predictions (FutureDet, FaF*)."""
    device = parse_device(device)
    if out is not None:  # a folder out gets <method>.parquet, like futuredet.infer does
        target = out if out.suffix == ".parquet" else \
            out / f"{method or Path(run).resolve().name}.parquet"
        output(target, OutputKind.FILE)
    from futuredet.infer import infer

    r = infer(run, data, out, split=None if split == "all" else split, method=method,
              batch_size=batch_size, device=device, overrides=tuple(set_ or ()))
    t = Table(title=f"fd infer → {r.out}", show_header=False)
    t.add_row("method", r.method)
    t.add_row("frames", str(r.frames))
    t.add_row(r.kind, str(r.rows))
    t.add_row("throughput", f"{r.frames_per_s:.2f} frames/s")
    tot = max(r.timings["total_s"], 1e-9)
    t.add_row("time share data / model / decode / association",
              " / ".join(f"{100 * r.timings[k] / tot:.0f} %"
                         for k in ("data_s", "model_s", "decode_s", "assoc_s")))
    _console.print(t)


