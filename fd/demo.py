"""`fd demo`: the main job, end to end on the embedded default (the simulated world).

synth (default world) → prepare → simulated detector → baselines (cp, cp-static, cv) →
evaluate (paper profile, K = 1 and 5) → breakdown report (paper Table 1) and plots. The
detections and predictions get their `methods` rows as `fd detect` / `fd run-baselines` write
them.

Every stage writes into one workspace folder and is skipped on a rerun when its output is
already there (each stage's output is written atomically, so "there" means "finished").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

from baselines.constant import Baseline, write_baselines
from fd.commands.detections import record_baselines, record_simdet
from pipeline.evaluate import evaluate_workspace
from pipeline.io import check_writable_dir, write_bytes_atomic, write_json_atomic
from pipeline.methods import methods_recorder
from pipeline.prepare import prepare_workspace
from pipeline.simdet import SimDetConfig, write_simdet
from pipeline.synth import SynthConfig, synthesize
from reports.plots import plot_bev, plot_pr
from reports.query import connect_workspace
from reports.render import ReportFormat, ReportTable, report_table

DATASET_DIR = "dataset"
DETECTIONS = "simdet"
BASELINES = ("cp", "cp-static", "cv")


@dataclass(frozen=True)
class DemoConfig:
    """Settings of `fd demo`; defaults are the documented default world."""

    out: Path = Path("ws/demo")
    scenes: int = 20
    duration_s: float = 20.0
    seed: int = 0
    workers: int = 2
    split: str = "val"
    ks: tuple[int, ...] = (1, 5)
    classes: tuple[str, ...] = ("car", "pedestrian")


@dataclass
class DemoResult:
    out: Path
    outputs: dict[str, Path] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    breakdown: str = ""


def run_demo(config: DemoConfig, console: Console | None = None) -> DemoResult:
    """Run (or resume) every stage of the demo; returns the output paths and stage timings."""
    console = console or Console()
    ws = check_writable_dir(Path(config.out))
    result = DemoResult(ws)
    synth_cfg = SynthConfig(scenes=config.scenes, duration_s=config.duration_s, seed=config.seed)
    dataroot = ws / DATASET_DIR
    det_path = ws / "detections" / f"{DETECTIONS}.parquet"
    pred_path = ws / "predictions" / f"{DETECTIONS}-baselines.parquet"
    eval_dir = ws / "eval"
    reports_dir = ws / "reports"

    def stage(name: str, done: Path, fn: Callable[[], object]) -> None:
        if done.exists():
            result.skipped.append(name)
            console.print(f"[dim]✓ {name}: reusing {done}[/dim]")
            result.outputs[name] = done
            return
        console.rule(f"[bold]{name}")
        t0 = time.perf_counter()
        fn()
        result.seconds[name] = time.perf_counter() - t0
        result.outputs[name] = done
        console.print(f"✓ {name} in {result.seconds[name]:.1f} s → {done}")

    stage("synth", dataroot / synth_cfg.version / "scene.json",
          lambda: synthesize(synth_cfg, dataroot, workers=config.workers))
    stage("prepare", ws / "prepare.json",
          lambda: prepare_workspace(dataroot, synth_cfg.version, ws, workers=config.workers))

    def detect() -> None:
        simdet = SimDetConfig(method=DETECTIONS, seed=config.seed)
        record = methods_recorder(ws)
        path, _ = write_simdet(ws, det_path, split=config.split, config=simdet)
        record_simdet(record, path, simdet)

    def baselines() -> None:
        record = methods_recorder(ws)
        path, preds = write_baselines(ws, DETECTIONS, [Baseline(b) for b in BASELINES],
                                      pred_path, split=config.split)
        record_baselines(record, path, preds, config.split)

    stage("detect (simulated)", det_path, detect)
    stage("baselines", pred_path, baselines)
    stage("evaluate", eval_dir / "evaluate.json",
          lambda: evaluate_workspace(ws, pred_path, split=config.split, classes=config.classes,
                                     ks=config.ks, out=eval_dir))

    def reports() -> None:
        parts = []
        for cls in config.classes:
            text = report_table(ReportTable.BREAKDOWN, eval_dir=eval_dir,
                                fmt=ReportFormat.MARKDOWN, k=1, cls=cls)
            parts.append(f"### {cls}, K=1\n\n{text}\n")
            write_bytes_atomic(text.encode(), reports_dir / f"breakdown_{cls}.md")
            results = report_table(ReportTable.RESULTS, eval_dir=eval_dir,
                                   fmt=ReportFormat.MARKDOWN, k=1, cls=cls)
            write_bytes_atomic(results.encode(), reports_dir / f"results_{cls}.md")
            plot_pr(eval_dir=eval_dir, cls=cls, k=1,
                    out=reports_dir / f"pr_{cls}_k1.png")
        plot_bev(ws, _busiest_val_sample(ws, config.split), out=reports_dir / "bev.png")
        write_bytes_atomic("\n".join(parts).encode(), reports_dir / "breakdown.md")

    stage("report", reports_dir / "breakdown.md", reports)
    result.breakdown = (reports_dir / "breakdown.md").read_text()
    write_json_atomic({"config": config, "seconds": result.seconds, "skipped": result.skipped,
                       "outputs": result.outputs}, ws / "demo.json")
    return result


def _busiest_val_sample(ws: Path, split: str) -> str:
    """The val keyframe with the most moving cars (a picture worth looking at)."""
    con = connect_workspace(ws)
    row = con.execute("""
        SELECT t.sample_token FROM gt_tracks t JOIN samples s USING (sample_token)
        WHERE s.split = ? AND t."class" = 'car'
        GROUP BY 1 ORDER BY count(*) FILTER (t.subclass IN ('linear', 'nonlinear')) DESC,
                 count(*) DESC, 1 LIMIT 1""", [split]).fetchone()
    return row[0]


def print_summary(result: DemoResult, console: Console) -> None:
    console.rule("[bold]fd demo: summary")
    console.print(result.breakdown)
    table = Table(title="outputs")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    table.add_column("output")
    for name, path in result.outputs.items():
        secs = "reused" if name in result.skipped else f"{result.seconds.get(name, 0):.1f}"
        table.add_row(name, secs, str(path))
    console.print(table)
    console.print(f"Query it: fd query -w {result.out} \"SELECT * FROM metrics WHERE metric='AP_f' "
                  "AND subclass='mean'\"")
    console.print("† methods built on the simulated detector (noisy ground truth), not a learned model.")
