"""`fd demo`: the main job, end to end on the embedded default (the simulated world).

synth (default world) → prepare → simulated detector → baselines (cp, cp-static, cv) →
evaluate (paper profile, K = 1 and 5, `RESAMPLES` cluster-bootstrap resamples) → breakdown
report (paper Table 1, every cell with its 95 % interval) and plots. The
detections and predictions get their `methods` rows from the stage functions, as `fd detect` /
`fd run-baselines` do.

Every stage writes into one workspace folder, atomically, and records its key (its settings
and its input's key) in W/state/<stage>.json (`pipeline.stages`). A rerun skips the stages
whose key is recorded and whose output exists, so it resumes after an interrupt; a workspace
holding a demo of other settings (`--scenes 5` into a 20-scene workspace) is refused with one
line before anything is written, never reused.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from baselines.constant import Baseline, write_baselines
from fd.terminal import print_table, print_text
from pipeline.classes import CLASSES, KS
from pipeline.evaluate import evaluate_workspace
from pipeline.evaluate.bootstrap import TooFewClusters
from pipeline.evaluate.config import make_bootstrap
from pipeline.io import check_writable_dir, write_bytes_atomic, write_json_atomic
from pipeline.prepare import prepare_workspace
from pipeline.simdet import SimDetConfig, write_simdet
from pipeline.stages import Stage, StageState
from pipeline.synth import SynthConfig, synthesize
from reports.plots import plot_bev, plot_pr
from reports.query import connect_workspace
from reports.render import ReportFormat, ReportTable, report_table

DATASET_DIR = "dataset"
DETECTIONS = "simdet"
BASELINES = ("cp", "cp-static", "cv")
STATE_DIR = "state"  # the stages' records (`pipeline.stages`)
# bootstrap resamples of the demo's evaluation: its breakdown with 95 % intervals for about
# 3 s of CPU on the default world (docs/results/uncertainty.md)
RESAMPLES = 200
LABELS = {"synth": "synth", "prepare": "prepare", "detect": "detect (simulated)",
          "baselines": "baselines", "evaluate": "evaluate", "report": "report"}


@dataclass(frozen=True)
class DemoConfig:
    """Settings of `fd demo`; defaults are the documented default world."""

    out: Path = Path("ws/demo")
    scenes: int = 20
    duration_s: float = 20.0
    seed: int = 0
    workers: int = 2
    split: str = "val"
    ks: tuple[int, ...] = KS
    classes: tuple[str, ...] = CLASSES


@dataclass
class DemoResult:
    out: Path
    outputs: dict[str, Path] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    breakdown: str = ""


def demo_stages(config: DemoConfig) -> tuple[Stage, ...]:
    """The demo's stages in order, each keyed by its settings and its input's key
    (`pipeline.stages`); `workers` changes no output and is no setting."""
    ws = Path(config.out)
    synth_cfg = SynthConfig(scenes=config.scenes, duration_s=config.duration_s, seed=config.seed)
    dataroot = ws / DATASET_DIR
    reports_dir = ws / "reports"
    specs = [
        ("synth", {"scenes": config.scenes, "duration_s": config.duration_s,
                   "seed": config.seed, "version": synth_cfg.version},
         [dataroot / synth_cfg.version / "scene.json"]),
        ("prepare", {"version": synth_cfg.version}, [ws / "prepare.json"]),
        ("detect", {"method": DETECTIONS, "seed": config.seed, "split": config.split},
         [ws / "detections" / f"{DETECTIONS}.parquet"]),
        ("baselines", {"baselines": list(BASELINES), "split": config.split},
         [ws / "predictions" / f"{DETECTIONS}-baselines.parquet"]),
        ("evaluate", {"split": config.split, "classes": list(config.classes),
                      "ks": list(config.ks), "bootstrap": RESAMPLES},
         [ws / "eval" / "evaluate.json"]),
        ("report", {"classes": list(config.classes)}, [reports_dir / "breakdown.md"]),
    ]
    out: list[Stage] = []
    for name, cfg, outputs in specs:
        if out:
            cfg = {**cfg, "input": out[-1].key}
        out.append(Stage.of(name, cfg, outputs))
    return tuple(out)


def run_demo(config: DemoConfig, console: Console | None = None) -> DemoResult:
    """Run (or resume) every stage of the demo; returns the output paths and stage timings.
    A workspace holding any stage's output for other settings (or with no recorded key) is
    an FdInputError naming the first changed setting, before anything is written."""
    console = console or Console()
    ws = check_writable_dir(Path(config.out))
    result = DemoResult(ws)
    stages = {s.name: s for s in demo_stages(config)}
    state = StageState(ws / STATE_DIR)
    state.check(list(stages.values()), f"{ws} holds another demo")
    synth_cfg = SynthConfig(scenes=config.scenes, duration_s=config.duration_s, seed=config.seed)
    dataroot = ws / DATASET_DIR
    det_path, pred_path = stages["detect"].outputs[0], stages["baselines"].outputs[0]
    eval_dir = ws / "eval"
    reports_dir = ws / "reports"

    def stage(name: str, fn: Callable[[], object]) -> None:
        s, label = stages[name], LABELS[name]
        done = s.outputs[0]
        result.outputs[label] = done
        if state.done(s):
            result.skipped.append(label)
            console.print(f"[dim]✓ {label}: reusing {done}[/dim]")
            return
        console.rule(f"[bold]{label}")
        t0 = time.perf_counter()
        state.run(s, lambda: fn() and None)  # the stage's own result is not its record
        result.seconds[label] = time.perf_counter() - t0
        console.print(f"✓ {label} in {result.seconds[label]:.1f} s → {done}")

    # a begun synth of these very settings (killed after its dataset was renamed into place)
    stage("synth", lambda: synthesize(synth_cfg, dataroot, workers=config.workers,
                                      overwrite=state.owned(stages["synth"])))
    stage("prepare",
          lambda: prepare_workspace(dataroot, synth_cfg.version, ws, workers=config.workers))

    stage("detect", lambda: write_simdet(ws, det_path, split=config.split,
                                         config=SimDetConfig(method=DETECTIONS,
                                                             seed=config.seed)))
    stage("baselines", lambda: write_baselines(ws, DETECTIONS, [Baseline(b) for b in BASELINES],
                                               pred_path, split=config.split))
    def evaluate() -> None:
        settings = {"split": config.split, "classes": config.classes, "ks": config.ks,
                    "out": eval_dir}
        try:
            evaluate_workspace(ws, pred_path, bootstrap=make_bootstrap(RESAMPLES), **settings)
        except TooFewClusters as exc:  # a world too small to resample: no intervals
            console.print(f"[yellow]no intervals: {exc}[/yellow]")
            evaluate_workspace(ws, pred_path, **settings)

    stage("evaluate", evaluate)

    def reports() -> None:
        parts = []
        ci = (eval_dir / "metric_differences.parquet").exists()  # resampled
        for cls in config.classes:
            text = report_table(ReportTable.BREAKDOWN, eval_dir=eval_dir,
                                fmt=ReportFormat.MARKDOWN, k=1, cls=cls, ci=ci)
            parts.append(f"### {cls}, K=1\n\n{text}\n")
            write_bytes_atomic(text.encode(), reports_dir / f"breakdown_{cls}.md")
            results = report_table(ReportTable.RESULTS, eval_dir=eval_dir,
                                   fmt=ReportFormat.MARKDOWN, k=1, cls=cls)
            write_bytes_atomic(results.encode(), reports_dir / f"results_{cls}.md")
            plot_pr(eval_dir=eval_dir, cls=cls, k=1,
                    out=reports_dir / f"pr_{cls}_k1.png")
        plot_bev(ws, _busiest_val_sample(ws, config.split), out=reports_dir / "bev.png")
        write_bytes_atomic("\n".join(parts).encode(), reports_dir / "breakdown.md")

    stage("report", reports)
    result.breakdown = (reports_dir / "breakdown.md").read_text()
    write_json_atomic({"config": config, "seconds": result.seconds, "skipped": result.skipped,
                       "outputs": result.outputs,
                       "keys": {n: s.key for n, s in stages.items()}}, ws / "demo.json")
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
    """The breakdown (markdown, never wrapped), the stage times and how to query them."""
    console.rule("[bold]fd demo: summary")
    print_text(console, result.breakdown)
    print_table(console, "outputs", ["stage", "seconds", "output"],
                [[name, "reused" if name in result.skipped else
                  f"{result.seconds.get(name, 0):.1f}", str(path)]
                 for name, path in result.outputs.items()], right=["seconds"])
    print_text(console, f"Query it: fd query -w {result.out} \"SELECT * FROM metrics WHERE "
                        "metric='AP_f' AND subclass='mean'\"")
    print_text(console, "† methods built on the simulated detector (noisy ground truth), not a "
                        "learned model.")
