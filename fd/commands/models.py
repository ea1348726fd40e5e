"""`fd train` and `fd infer`: the learned models of `fd.families` — the detector, FutureDet
and FaF* (`futuredet`) and the Trajectron++-style forecaster (`trajectron`, which forecasts
tracks) — dispatched through the family table.

The training and inference modules load torch; they are imported when the command runs so
that `fd --help` and the other commands start without it. A run folder's `config.json` says
which model it holds (`method`), so `--resume` and `fd infer` need no `--config`."""

from __future__ import annotations

import enum
from pathlib import Path

import typer

from fd.families import NAMES, family
from fd.options import DEVICE_HELP, EXIT_INTERRUPTED, output
from fd.options import device as parse_device
from fd.terminal import console as make_console
from fd.terminal import print_pairs
from futuredet.config import Preset
from pipeline.errors import FdInputError
from pipeline.io import read_json
from pipeline.workspace import OutputKind

Model = enum.Enum("Model", {n.upper(): n for n in NAMES}, type=str)  # the --config choices


def _run_method(run: Path) -> str | None:
    """The `method` recorded in RUN/config.json (None when the run has none yet, or the record
    is no JSON object: the model's own loader then reports what is wrong with it)."""
    path = Path(run) / "config.json"
    record = read_json(path, "run config") if path.is_file() else None
    return record.get("method") if isinstance(record, dict) else None

_console = make_console()


def train_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace (fd prepare / fd synth)."),
    out: Path = typer.Option(..., "--out", help="Run folder (config, checkpoints, train_log)."),
    config: Model = typer.Option(Model.DETECTOR, "--config",  # noqa: B008
                                 help="Model to train (--resume: the run's own)."),
    preset: Preset = typer.Option(Preset.CPU, "--preset",  # noqa: B008
                                  help="Scale: cpu (default) or nuscenes (not for trajectron)."),
    set_: list[str] | None = typer.Option(None, "--set",
                                             help="Config override key=value (repeatable)."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, max=10_000,
                                      help="Epochs (overrides train.epochs)."),
    max_steps: int | None = typer.Option(None, "--max-steps", min=1, max=10**9,
                                            help="Stop after this many optimizer steps in total."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly."),
    device: str | None = typer.Option(None, "--device", help=DEVICE_HELP),
) -> None:
    """Train a model of `fd.families` (detector, FutureDet, FaF*, Trajectron++-style). Ctrl-C
    saves a checkpoint, exit code 130."""
    device = parse_device(device)
    output(out, OutputKind.FOLDER)
    method = (_run_method(out) if resume else None) or Model(config).value
    overrides = list(set_ or []) + ([f"train.epochs={epochs}"] if epochs is not None else [])
    changed = not resume or bool(overrides)
    fam = family(method if method in NAMES else Model.DETECTOR.value)
    cfg = fam.config_from_json(fam.make_config(preset.value, overrides)) if changed else None
    r = fam.train(cfg, data, out, resume=resume, max_steps=max_steps, device=device)
    rate = ("agents / s", f"{r.agents_per_s:.0f}") if fam.reads_tracks else \
        ("samples / s", f"{r.samples_per_s:.2f}")
    pairs = [("epochs done", str(r.epochs_done)), ("optimizer steps", str(r.global_step)),
             ("last loss", f"{r.last_loss:.4f}"), rate]
    if not fam.reads_tracks:
        pairs.append(("data loading share", f"{100 * r.data_share:.1f} %"))
    pairs += [(f"val {k}", "– (validation failed)" if v is None else f"{v:.4f}")
              for k, v in r.val.items()]
    if r.interrupted:
        pairs.append(("status", "interrupted — resumable with --resume"))
    print_pairs(_console, f"fd train → {r.run}", pairs)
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
    tracks: str | None = typer.Option(None, "--tracks",
                                      help="Trajectron runs: the tracks to forecast (a W/tracks/ "
                                           "name or a path, from fd track)."),
    k: int = typer.Option(5, "--k", min=1, max=25,
                          help="Trajectron runs: hypotheses per detection (latent modes)."),
) -> None:
    """Run a trained model → detections (detector) or predictions (FutureDet, FaF*;
    Trajectron from tracks)."""
    device = parse_device(device)
    name = _run_method(run)  # none or unknown: the detector's loader says what is wrong
    fam = family(name if name in NAMES else Model.DETECTOR.value)
    if fam.reads_tracks:
        if tracks is None:
            raise FdInputError("a trajectron run forecasts tracks: pass --tracks NAME (fd track)")
        if set_:
            raise FdInputError("--set is not available for trajectron runs")
    elif tracks is not None:
        raise FdInputError(f"--tracks is for trajectron runs; {run} is not one")
    if not fam.reads_tracks and out is not None:
        # a folder out gets <method>.parquet, like futuredet.infer does
        target = out if out.suffix == ".parquet" else \
            out / f"{method or Path(run).resolve().name}.parquet"
        output(target, OutputKind.FILE)
    elif fam.reads_tracks:
        out = output(out, OutputKind.FILE)
    i = fam.infer(run, data, out, split=None if split == "all" else split, method=method,
                  overrides=tuple(set_ or ()), batch_size=batch_size, device=device,
                  tracks=tracks, k=k)
    r = i.result
    if fam.reads_tracks:
        _console.print(f"fd infer → {r.path}: {r.method}, {r.agents} agents × {r.hypotheses} "
                       f"hypotheses, {r.rows} rows, {r.agents_per_s:,.0f} agents/s")
        return
    tot = max(r.timings["total_s"], 1e-9)
    print_pairs(_console, f"fd infer → {r.out}", [
        ("method", r.method), ("frames", str(r.frames)), (r.kind, str(r.rows)),
        ("throughput", f"{r.frames_per_s:.2f} frames/s"),
        ("time share data / model / decode / association",
         " / ".join(f"{100 * r.timings[k] / tot:.0f} %"
                    for k in ("data_s", "model_s", "decode_s", "assoc_s")))])


