"""`fd detect --simulated`, `fd track` and `fd run-baselines`: detections, tracks and the
baselines' forecasts (each stage function records its own methods rows)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.compute as pc
import typer
from rich.console import Console

from baselines.constant import BaselineConfig, parse_baselines, write_baselines
from baselines.tracking import TrackerConfig, write_tracks
from fd.options import SEED_MAX, output
from pipeline.classes import PerClass
from pipeline.errors import FdInputError
from pipeline.simdet import SimDetConfig, write_simdet
from pipeline.workspace import OutputKind

_console = Console(stderr=True)


def run_baselines_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder W."),
    detections: str = typer.Option(None, "--detections",
                                   help="Detections: a name in W/detections/ or a path."),
    tracks: str = typer.Option(None, "--tracks",
                               help="Instead of --detections: a tracks table (W/tracks/ name or "
                                    "path); velocities from the tracks' last two positions."),
    methods: str = typer.Option("cp,cp-static,cv", "--methods",
                                help="Comma-separated baselines: cp, cp-static, cv, cv-multi."),
    split: str = typer.Option(None, "--split", help="Keep detections of this split only."),
    out: Path = typer.Option(None, "--out",
                             help="Output predictions file [W/predictions/<det>-baselines.parquet]."),
    fallback_dt_s: float = typer.Option(0.5, "--fallback-dt-s", min=0.05, max=10.0,
                                        help="Step offset (s) where the scene ends before t+6."),
    static_min_iou: float = typer.Option(0.0, "--static-min-iou", min=0.0, max=1.0,
                                         help="cp-static: IoU(box, box + v·Δt6) must exceed this."),
) -> None:
    """Constant-position / stationary-only / constant-velocity forecasts from detections."""
    chosen = parse_baselines(methods)
    path, preds = write_baselines(data, detections, chosen, out=output(out, OutputKind.FILE),
                                  split=split,
                                  config=BaselineConfig(fallback_dt_s, static_min_iou),
                                  tracks=tracks)
    counts = preds.filter(pc.equal(preds.column("step"), 0)).group_by("method") \
        .aggregate([("detection_id", "count")]).to_pylist()
    for r in sorted(counts, key=lambda r: r["method"]):
        _console.print(f"  {r['method']}: {r['detection_id_count']} forecasts")
    _console.print(f"[green]wrote[/green] {path} ({preds.num_rows} rows)")


def detect_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder W."),
    simulated: bool = typer.Option(False, "--simulated",
                                   help="Use the simulated noisy-ground-truth detector."),
    split: str = typer.Option(None, "--split", help="Detect on this split only."),
    seed: int = typer.Option(0, "--seed", min=0, max=SEED_MAX,
                             help="Random seed of the simulated detector."),
    method: str = typer.Option("simdet", "--method", help="Method name written to the table."),
    out: Path = typer.Option(None, "--out", help="Output file [W/detections/<method>.parquet]."),
    velocity: str = typer.Option("past", "--velocity",
                                 help="Simulated velocity: past (backward difference of the "
                                      "ground truth) or central (the devkit's, 0.5 s ahead)."),
) -> None:
    """Write a `detections` table (the simulated detector, --simulated)."""
    if not simulated:
        raise FdInputError("only the simulated detector exists so far: pass --simulated "
                           "(or use `fd infer` with a trained model)")
    cfg = SimDetConfig(method=method, seed=seed, velocity=velocity)
    path, det = write_simdet(data, out=output(out, OutputKind.FILE), split=split, config=cfg)
    n_fp = det.column("source_instance_token").null_count
    _console.print(f"[yellow]simulated[/yellow] detections (noisy ground truth, {cfg.velocity.value} "
                   f"velocity), seed {seed}: "
                   f"{det.num_rows} boxes, {n_fp} false positives")
    _console.print(f"[green]wrote[/green] {path} (+ {path.with_suffix('.json').name})")


def track_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder W."),
    detections: str = typer.Option(..., "--detections",
                                   help="Detections: a name in W/detections/ or a path."),
    split: str = typer.Option(None, "--split", help="Track the detections of this split only."),
    method: str = typer.Option(None, "--method",
                               help="Tracks table name [<detections method>-track / -oracle]."),
    out: Path = typer.Option(None, "--out", help="Output file [W/tracks/<method>.parquet]."),
    oracle: bool = typer.Option(False, "--oracle",
                                help="Ground-truth identities for the boxes (a 2 m match) "
                                     "instead of the tracker."),
    score_threshold: float = typer.Option(0.0, "--score-threshold",
                                          help="Detections below it are not tracked."),
    max_dist_car_m: float = typer.Option(4.0, "--max-dist-car", min=0.1, max=50.0,
                                         help="Car gate (m) between a cast-back detection and "
                                              "a track."),
    max_dist_pedestrian_m: float = typer.Option(1.0, "--max-dist-pedestrian", min=0.1,
                                                max=50.0, help="Pedestrian gate (m)."),
    max_age: int = typer.Option(3, "--max-age", min=1, max=100,
                                help="A track may miss max_age − 1 keyframes."),
    rule: str = typer.Option("centerpoint", "--rule",
                             help="centerpoint: CenterPoint's PubTracker exactly; fd: fd's own "
                                  "variant (coast by the current Δt, ties nearest-first, no "
                                  "reset on an empty keyframe)."),
) -> None:
    """Detections → tracks (CenterPoint's greedy tracker, or --oracle identities)."""
    cfg = TrackerConfig(rule=rule, score_threshold=score_threshold, max_age=max_age,
                        gate_m=PerClass(car=max_dist_car_m, pedestrian=max_dist_pedestrian_m))
    path, _, summary = write_tracks(data, detections, out=output(out, OutputKind.FILE),
                                         split=split, method=method, config=cfg, oracle=oracle)
    _console.print(f"rule {cfg.rule.value}: {summary.detections} detections → {summary.tracks} tracks in "
                   f"{summary.scenes} scene(s); keyframes not covered (tracks broken there): "
                   f"{summary.breaks}")
    _console.print(f"[green]wrote[/green] {path} (+ {path.with_suffix('.json').name})")
