"""CLI commands of the benchmark workflow: `run-baselines`, `detect`, `report`, `query`."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console

from pipeline.errors import FdInputError

_console = Console(stderr=True)


def run_baselines_command(
    data: Path = typer.Option(..., "--data", help="Prepared workspace folder W."),
    detections: str = typer.Option(..., "--detections",
                                   help="Detections: a name in W/detections/ or a path."),
    methods: str = typer.Option("cp,cp-static,cv", "--methods",
                                help="Comma-separated baselines: cp, cp-static, cv."),
    split: str = typer.Option(None, "--split", help="Keep detections of this split only."),
    out: Path = typer.Option(None, "--out",
                             help="Output predictions file [W/predictions/<det>-baselines.parquet]."),
    fallback_dt_s: float = typer.Option(0.5, "--fallback-dt-s",
                                        help="Step offset (s) where the scene ends before t+6."),
    static_min_iou: float = typer.Option(0.0, "--static-min-iou",
                                         help="cp-static: IoU(box, box + v·Δt6) must exceed this."),
) -> None:
    """Constant-position / stationary-only / constant-velocity forecasts from detections."""
    from baselines.constant import BaselineConfig, parse_baselines, write_baselines

    chosen = parse_baselines(methods)
    path, preds = write_baselines(data, detections, chosen, out=out, split=split,
                                  config=BaselineConfig(fallback_dt_s, static_min_iou))
    import pyarrow.compute as pc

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
    seed: int = typer.Option(0, "--seed", help="Random seed of the simulated detector."),
    method: str = typer.Option("simdet", "--method", help="Method name written to the table."),
    out: Path = typer.Option(None, "--out", help="Output file [W/detections/<method>.parquet]."),
) -> None:
    """Write a `detections` table (today: the simulated detector, --simulated)."""
    if not simulated:
        raise FdInputError("only the simulated detector exists so far: pass --simulated "
                           "(or use `fd infer` with a trained model)")
    from pipeline.simdet import SimDetConfig, write_simdet

    path, det = write_simdet(data, out=out, split=split,
                             config=SimDetConfig(method=method, seed=seed))
    n_fp = det.column("source_instance_token").null_count
    _console.print(f"[yellow]simulated[/yellow] detections (noisy ground truth), seed {seed}: "
                   f"{det.num_rows} boxes, {n_fp} false positives")
    _console.print(f"[green]wrote[/green] {path} (+ {path.with_suffix('.json').name})")


def report_command(
    table: str = typer.Option(None, "--table", help="Report table: breakdown | results."),
    plot: str = typer.Option(None, "--plot", help="Plot instead: pr | bev."),
    eval_dir: Path = typer.Option(None, "--eval", help="Evaluation folder E (metrics.parquet)."),
    workspace: Path = typer.Option(None, "--workspace", help="Workspace W (reads W/eval/)."),
    fmt: str = typer.Option("markdown", "--format", help="markdown | csv | latex."),
    out: Path = typer.Option(None, "--out", help="Write here instead of stdout (PNG for plots)."),
    k: int = typer.Option(1, "--k", help="Top-K of the forecasts (1 or 5)."),
    cls: str = typer.Option("car", "--class", help="Object class."),
    sample: str = typer.Option(None, "--sample", help="bev: the sample token to draw."),
    method: str = typer.Option(None, "--method", help="Plots: method(s), comma-separated."),
    threshold: float = typer.Option(None, "--threshold",
                                    help="pr: one current-frame threshold (m) [average of all]."),
) -> None:
    """Paper-style tables (DuckDB SQL over `metrics`) and plots (PR curves, bird's-eye view)."""
    from pipeline.io import write_bytes_atomic

    if (table is None) == (plot is None):
        raise FdInputError("give exactly one of --table breakdown|results or --plot pr|bev")
    if table is not None:
        from reports.render import ReportFormat, ReportTable, report_table

        text = report_table(_choice(ReportTable, table, "--table"), eval_dir=eval_dir,
                            workspace=workspace, fmt=_choice(ReportFormat, fmt, "--format"),
                            k=k, cls=cls)
        if out is None:
            sys.stdout.write(text)
        else:
            write_bytes_atomic(text.encode(), out)
            _console.print(f"[green]wrote[/green] {out}")
        return
    from reports.plots import PlotKind, plot_bev, plot_pr

    kind = _choice(PlotKind, plot, "--plot")
    methods = [m.strip() for m in method.split(",") if m.strip()] if method else None
    if kind is PlotKind.PR:
        path = plot_pr(eval_dir=eval_dir, workspace=workspace, cls=cls, k=k, methods=methods,
                       threshold_m=threshold, out=out)
    else:
        if sample is None or workspace is None:
            raise FdInputError("--plot bev needs --workspace W and --sample TOKEN")
        path = plot_bev(workspace, sample, methods=methods, out=out)
    _console.print(f"[green]wrote[/green] {path}")


def query_command(
    sql: str = typer.Argument(..., help="One SELECT / WITH query."),
    workspace: Path = typer.Option(Path("."), "--workspace", "-w", help="Workspace folder W."),
    fmt: str = typer.Option("markdown", "--format", help="markdown | csv | json."),
) -> None:
    """Read-only DuckDB SQL over every table of a workspace (views by table name)."""
    from reports.query import OutputFormat, query_workspace

    sys.stdout.write(query_workspace(workspace, sql, _choice(OutputFormat, fmt, "--format")))


def _choice(enum_cls, value: str, option: str):
    try:
        return enum_cls(value)
    except ValueError:
        raise FdInputError(f"{option} must be one of "
                           + ", ".join(e.value for e in enum_cls) + f", got {value!r}") from None
