"""`fd evaluate`, `fd import`, `fd export`: scoring and the submission formats."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import typer

from fd.options import csv_list, int_list, output
from fd.terminal import console as make_console
from fd.terminal import print_table
from pipeline.classes import CLASSES, KS
from pipeline.errors import FdInputError
from pipeline.evaluate import Profile, evaluate_workspace
from pipeline.evaluate.config import MAX_K, MAX_RESAMPLES, BootstrapUnit, make_bootstrap
from pipeline.formats import Format, import_submission, submission_kind, write_nuscenes_json
from pipeline.io import read_table, write_bytes_atomic, write_json_atomic, write_parquet_atomic
from pipeline.schemas import HORIZON_STEPS, check_method_name
from pipeline.workspace import OutputKind, Workspace, resolve_table
from reports.render import NOTE_DASH, NOTE_MAP_DET, NOTE_SINGLE, SINGLE_MARK


def evaluate_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder."),
    predictions: Path = typer.Option(..., "--predictions",
                                     help="predictions or detections Parquet file or folder."),
    split: str = typer.Option("val", "--split", help="Split of the workspace to evaluate."),
    classes: str = typer.Option(",".join(CLASSES), "--classes",
                                help="Comma-separated classes."),
    k: str = typer.Option(",".join(map(str, KS)), "--k",
                          help=f"Comma-separated top-K values, each in 1..{MAX_K}."),
    profile: Profile = typer.Option(Profile.PAPER, "--profile", help="Metric profile."),  # noqa: B008
    horizon_steps: int = typer.Option(HORIZON_STEPS, "--horizon-steps", min=0, max=HORIZON_STEPS,
                                      help="Forecast horizon in keyframes (0 = detection only)."),
    allow_subset: bool = typer.Option(False, "--allow-subset",
                                      help="Restrict ground truth to the samples predicted."),
    max_range_m: float | None = typer.Option(
        None, "--max-range-m",
        help="Cap every class's range (m): GT and detections at or beyond it are dropped "
             "[default: the class ranges, car 50, pedestrian 40]."),
    bootstrap: int = typer.Option(
        0, "--bootstrap",
        help=f"Cluster-bootstrap resamples for 95 % intervals and paired method differences "
             f"(0 = off, else 2 … {MAX_RESAMPLES}; docs/metric.md \"Bootstrap intervals\")."),
    bootstrap_unit: str = typer.Option(
        BootstrapUnit.SEGMENT.value, "--bootstrap-unit",
        help="What a resample draws: segment (--segment-length consecutive keyframes of one "
             "scene) or scene (whole scenes)."),
    segment_length: int = typer.Option(8, "--segment-length",
                                       help="Keyframes per segment (--bootstrap-unit segment)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the resamples: same seed, same bytes."),
    out: Path = typer.Option(..., "--out", help="Output folder for metrics/matches/evaluate.json."),
) -> None:
    """Forecasting AP, detection AP, ADE/FDE/MR per class, subclass and K."""
    boot = make_bootstrap(bootstrap, bootstrap_unit, segment_length, seed)
    output(out, OutputKind.FOLDER)
    if not Path(predictions).exists():
        raise FdInputError(_missing_predictions(predictions))
    result = evaluate_workspace(data, predictions, split=split, bootstrap=boot,
                                classes=csv_list(classes, "--classes"),
                                ks=int_list(k, "--k", 1, MAX_K),
                                profile=profile, horizon_steps=horizon_steps,
                                allow_subset=allow_subset, max_range_m=max_range_m, out=out)
    console = make_console()
    if "subset" in result.summary:
        console.print(f"[yellow]--allow-subset: {result.summary['subset']}[/yellow]")
    print_summary(result, console)
    diffs = "" if result.differences is None else \
        f"metric_differences.parquet ({result.differences.num_rows} rows), "
    console.print(f"wrote {out}/metrics.parquet ({result.metrics.num_rows} rows), {diffs}"
                  f"matches.parquet ({result.num_matches} rows), evaluate.json")
    times = result.summary.get("timings_s", {})
    console.print("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items())
                  + f" (total {sum(times.values()):.2f} s)")


def _missing_predictions(predictions: Path) -> str:
    """The hint for a predictions path that does not exist: what writes predictions."""
    return (f"predictions not found: {predictions} (write them first: `fd run-baselines --data W "
            "--detections NAME` for the baselines, `fd infer --run RUN --data W` for a trained "
            "model, `fd import FILE --format futuredet-json` for a file)")


def print_summary(result, console) -> None:
    """One row per (method, class, K): threshold-averaged metrics, fitted to a terminal or
    printed whole as markdown elsewhere (`fd.terminal.print_table`)."""
    m = result.metrics.filter(pc.is_null(result.metrics["threshold_m"])).to_pylist()
    val = {(r["method"], r["class"], r["k"], r["subclass"], r["metric"]): r["value"] for r in m}
    keys = sorted({(r["method"], r["class"], r["k"]) for r in m})
    forecast = result.config.horizon_steps > 0
    cfg = result.config
    single = {name for name, v in result.summary.get("methods", {}).items()
              if v.get("max_hypotheses") == 1}
    title = (f"fd evaluate — profile {cfg.profile.value}, horizon {cfg.horizon_steps} steps, "
             f"{result.summary.get('scope', '')}")
    cols = ["method", "class", "K", "AP_det"]
    if forecast:
        cols += ["mAP_det", "AP_f", "mAP_f", "AP_f stat", "AP_f lin", "AP_f nonlin",
                 "ADE", "FDE", "MR", "FDE@60"]

    def f(x, pct=True):
        if x is None or (isinstance(x, float) and np.isnan(x)):
            return "–"
        return f"{100 * x:.1f}" if pct else f"{x:.2f}"

    rows, marked = [], False
    for method, cls, k in keys:
        def g(sc, metric, key=(method, cls, k)):
            return val.get((*key, sc, metric))

        mark = SINGLE_MARK if k > 1 and method in single else ""
        marked |= bool(mark)
        row = [method, cls, f"{k}{mark}", f(g("all", "AP_det"))]
        if forecast:
            row += [f(g("mean", "AP_det")), f(g("all", "AP_f")), f(g("mean", "AP_f")),
                    f(g("static", "AP_f")), f(g("linear", "AP_f")), f(g("nonlinear", "AP_f")),
                    f(g("all", "ADE"), False), f(g("all", "FDE"), False),
                    f(g("all", "MR")), f(g("all", "FDE@60"), False)]
        rows.append(row)
    notes = [(f"AP in %, averaged over thresholds; mAP = mean of static/linear/nonlinear; "
              f"ADE/FDE in m averaged over recall; MR = FDE > {cfg.miss_threshold_m:g} m among "
              "matches.")]
    if marked:
        notes.append(NOTE_SINGLE.replace("K = 5", "K > 1"))
    if forecast:
        notes.append(NOTE_MAP_DET)
    if any("–" in r for r in rows):
        notes.append(NOTE_DASH)
    print_table(console, title, cols, rows, right=cols[2:], notes=notes, keys=3)


def import_command(
    file: Path = typer.Argument(..., help="JSON file to import."),
    format: Format = typer.Option(..., "--format", help="Input format."),  # noqa: B008
    method: str = typer.Option(..., "--method", help="Method name recorded in the table."),
    data: Path = typer.Option(..., "--data", help="Workspace folder to write the table into."),
    out: Path = typer.Option(None, "--out", help="Output Parquet file (default: in the workspace)."),
) -> None:
    """Read a submission JSON into a `detections` or `predictions` table."""
    check_method_name(method)
    kind = submission_kind(format)
    target = output(out if out is not None else Path(data) / kind / f"{method}.parquet",
                    OutputKind.FILE)
    path, table, summary = import_submission(file, format, method, data, out=target)
    skipped = summary.get("skipped_classes") or {}
    what = ", ".join(f"{n} {c}" for c, n in sorted(skipped.items()))
    make_console().print(f"imported {summary.get('samples', 0)} samples, {table.num_rows} rows "
                         f"→ {kind} table {path}" + (f" (skipped boxes of other classes: {what})"
                                                     if what else ""),
                         markup=False, highlight=False)


def export_command(
    format: Format = typer.Option(Format.NUSCENES_JSON, "--format", help="Output format."),  # noqa: B008
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder."),
    predictions: Path = typer.Option(..., "--predictions",
                                     help="predictions or detections Parquet file or folder."),
    split: str = typer.Option("val", "--split", help="Split whose samples are listed."),
    method: str = typer.Option(None, "--method", help="Method to export (if several)."),
    out: Path = typer.Option(..., "--out", help="Output JSON file."),
) -> None:
    """Write step-0 boxes as a nuScenes detection submission JSON, or (--format
    nuscenes-tracking) a tracks table as a nuScenes tracking submission JSON."""
    if format not in (Format.NUSCENES_JSON, Format.NUSCENES_TRACKING):
        raise FdInputError(f"--format {format.value} cannot be exported; known: nuscenes-json, "
                           "nuscenes-tracking")
    output(out, OutputKind.FILE)
    samples = Workspace(Path(data)).read("samples")
    tokens = [t for t, s in zip(samples.column("sample_token").to_pylist(),
                                samples.column("split").to_pylist()) if s == split]
    if not tokens:
        raise FdInputError(f"no sample of split {split!r} in {data}")
    if format is Format.NUSCENES_TRACKING:
        from baselines.track_metrics import tracking_submission

        doc = tracking_submission(read_table(predictions, "tracks"), tokens, method=method)
        write_bytes_atomic(json.dumps(doc).encode(), Path(out))
        n = sum(len(v) for v in doc["results"].values())
        make_console().print(f"wrote {out}: {len(doc['results'])} samples, {n} tracked boxes")
        return
    summary = write_nuscenes_json(read_table(predictions, "predictions"), tokens, out,
                                  method=method)
    make_console().print(f"wrote {out}: {summary['samples']} samples, {summary['boxes']} boxes")


def evaluate_tracks_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder."),
    tracks: str = typer.Option(..., "--tracks",
                               help="Comma-separated tracks tables: names in W/tracks/ or paths."),
    split: str = typer.Option("val", "--split", help="Split of the workspace to evaluate."),
    out: Path = typer.Option(..., "--out",
                             help="Output folder (an evaluation folder: its other files stay)."),
) -> None:
    """Tracking metrics (nuscenes-devkit's TrackingEval: AMOTA, AMOTP, MOTA, IDS, FRAG, recall)
    → OUT/tracking_metrics.parquet (the metrics table's columns) + tracking_evaluate.json."""
    import pyarrow as pa

    from baselines.track_metrics import check_tracks, evaluate_tracks

    output(out, OutputKind.FOLDER)
    ws = Workspace(Path(data))
    names = csv_list(tracks, "--tracks")
    paths = [resolve_table(ws.root, "tracks", n) for n in names]
    tables = [check_tracks(read_table(p, "tracks"), f"tracks {p}") for p in paths]
    metrics, summary = evaluate_tracks(pa.concat_tables(tables), ws.read("samples"),
                                       ws.read("gt_tracks"), ws.read("gt_boxes"), split)
    write_parquet_atomic(metrics, Path(out) / "tracking_metrics.parquet")
    write_json_atomic({"command": "evaluate-tracks", "split": split,
                       "tracks": [str(p) for p in paths], "metric": "nuscenes-devkit "
                       "TrackingEval, tracking_nips_2019", "summary": summary},
                      Path(out) / "tracking_evaluate.json")
    console = make_console()
    rows = {(r["method"], r["class"], r["metric"]): r["value"] for r in metrics.to_pylist()}
    for method in sorted(summary):
        for cls in ("car", "pedestrian", "mean"):
            vals = {m: rows[(method, cls, m)] for m in ("AMOTA", "AMOTP", "MOTA", "IDS", "FRAG",
                                                        "recall")}
            console.print(f"{method} {cls}: " + ", ".join(
                f"{m} {v:.3f}" if m not in ("IDS", "FRAG") else f"{m} {v:.0f}"
                for m, v in vals.items()))
    console.print(f"wrote {out}/tracking_metrics.parquet ({metrics.num_rows} rows), "
                  "tracking_evaluate.json")
