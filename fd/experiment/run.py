"""Running a grid: every not-done stage of `plan` in order (`run_experiment`), or exactly the
stages named (`stages=`, `fd experiment run --stage NAME`: its needs must be done; it writes
only its own outputs and its own E/state/NAME.json)."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fd.experiment.plan import (
    CHECKPOINT,
    EVAL_DIR,
    RECORD,
    Grid,
    PlannedStage,
    planned,
    variant_stages,
)
from fd.experiment.resolve import Variant, dependency_order, resolve_experiment, select
from fd.experiment.spec import ExperimentSpec
from fd.experiment.stage_functions import STAGES
from pipeline.classes import KS
from pipeline.errors import FdInputError
from pipeline.io import read_json, write_json_atomic
from pipeline.workspace import PREPARE_CONFIG, Workspace

Echo = Callable[[str], None]


def _workspace_sha(data: Path) -> str:
    ws = Workspace(Path(data))
    ws.require_dataset()
    return hashlib.sha256((Path(data) / PREPARE_CONFIG).read_bytes()).hexdigest()


def experiment_record(spec: ExperimentSpec, variants: Sequence[Variant], data: Path,
                      max_steps: int | None) -> dict:
    """E/experiment.json: the TOML as given and the grid it resolves to."""
    return {"experiment": spec.name, "file": spec.path, "toml": spec.text,
            "toml_sha256": hashlib.sha256(spec.text.encode()).hexdigest(),
            "data": str(Path(data).resolve()), "workspace_sha256": _workspace_sha(data),
            "max_steps": max_steps, "smoke": max_steps is not None,
            "split": spec.split, "classes": list(spec.classes), "ks": list(KS),
            "tables": list(spec.tables), "max_range_m": spec.max_range_m,
            "bootstrap": spec.bootstrap, "seeds": None if spec.seeds is None else list(spec.seeds),
            "variants": [{"name": v.name, "group": v.group_name, "seed": v.seed,
                          "role": v.role, "model": v.model, "run": v.run,
                          "decode_only": not v.trains, "evaluated": list(v.evaluated),
                          "baselines": list(v.spec.baselines) if v.detects else None,
                          "tracks": v.spec.tracks,
                          "k": v.spec.k if v.family.reads_tracks else None,
                          "inference_overrides": list(v.inference),
                          "config": v.config} for v in variants]}


def position(run: Path) -> dict[str, int]:
    """The training position (global_step, …) of RUN's last checkpoint (loads torch)."""
    import torch

    from pipeline.checkpoints import load_checkpoint, training_position

    ckpt = run / CHECKPOINT
    return training_position(load_checkpoint(ckpt, torch.device("cpu")), ckpt)


def _check_runs(grid: Grid, chosen: Sequence[Variant]) -> None:
    """Before anything is written: a run folder trained with other settings than its variant
    now declares, or past --max-steps, is an FdInputError."""
    for v in chosen:
        run = grid.run_dir(v)
        if not v.trains or not (run / CHECKPOINT).is_file() or grid.trained(v) is not None:
            continue
        old = v.family.training_settings(v.family.read_run_config(run))
        new = v.family.training_settings(v.config)
        diff = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
        if diff:
            k = diff[0]
            raise FdInputError(f"variant {v.name} changed since {run} was trained ({k}: "
                               f"{old.get(k)} → {new.get(k)}); remove {run} to retrain it or "
                               "give another --out")
        if grid.max_steps is not None:
            steps = position(run)["global_step"]
            if steps > grid.max_steps:
                raise FdInputError(f"{run} is trained to step {steps}, past --max-steps "
                                   f"{grid.max_steps}: a smoke run needs its own --out")


@dataclass(frozen=True)
class ExperimentResult:
    out: Path
    stages_run: tuple[str, ...]  # the stages that ran (empty: the grid was complete)
    report: Path | None


def _setup(spec: ExperimentSpec, data: Path, out: Path, only: Sequence[str],
           max_steps: int | None) -> tuple[Grid, tuple[Variant, ...], dict, Any]:
    """(grid, chosen variants in order, the record to write, the recorded one or None)."""
    variants = resolve_experiment(spec)
    chosen = dependency_order(select(variants, only))
    record = experiment_record(spec, variants, data, max_steps)
    old = read_json(out / RECORD, "experiment record") if (out / RECORD).is_file() else None
    if isinstance(old, dict) and old.get("workspace_sha256") not in (None,
                                                                     record["workspace_sha256"]):
        raise FdInputError(f"{out} holds an experiment on another workspace ({old.get('data')}); "
                           "give another --out")
    return Grid(spec, variants, out, max_steps), chosen, record, old


def prepare_grid(spec: ExperimentSpec, data: Path, out: Path, *, only: Sequence[str] = (),
                 max_steps: int | None = None) -> tuple[PlannedStage, ...]:
    """The planning run of an executor (`fd.executors`) that runs the stages as
    `--stage` jobs: what `run_experiment` checks and records (E/experiment.json) before it
    runs a stage, then the planned stages. FdInputError (nothing written) as there."""
    out = Path(out)
    grid, chosen, record, old = _setup(spec, data, out, only, max_steps)
    _check_runs(grid, chosen)
    if old != record:
        write_json_atomic(record, out / RECORD)
    return planned(grid, chosen)


def run_experiment(spec: ExperimentSpec, data: Path, out: Path, *, only: Sequence[str] = (),
                   stages: Sequence[str] = (), max_steps: int | None = None,
                   progress: bool = True, echo: Echo = print) -> ExperimentResult:
    """Train, infer, evaluate and report the grid `spec` on workspace `data` into `out`
    (package doc). `only`: these variants (and what they read); `stages`: exactly these
    planned stages (each needing its needs done; E/experiment.json must be the planning
    run's); `max_steps`: every run stops at this many optimizer steps (a smoke run;
    recorded in E/experiment.json and in the train stages' keys, so a longer run later
    resumes the runs and redoes what follows). Raises FdInputError before writing anything
    for a bad grid, workspace or run folder; Ctrl-C during training checkpoints the run and
    raises KeyboardInterrupt."""
    out = Path(out)
    grid, chosen, record, old = _setup(spec, data, out, only, max_steps)
    if stages:
        return _run_named(grid, planned(grid, chosen), stages, old, record, data, progress,
                          echo)
    _check_runs(grid, chosen)
    if old != record:
        write_json_atomic(record, out / RECORD)
    ran: list[str] = []
    for i, v in enumerate(chosen, 1):
        echo(f"[{i}/{len(chosen)}] {v.name} ({v.role}, {v.model}"
             + ("" if v.trains else f", decode-only: run of {v.run}") + ")")
        if not v.trains and grid.trained(v) is None:
            raise FdInputError(f"variant {v.name}: the run of {v.run} is not trained")
        for name, _, _ in variant_stages(grid, v):
            if run_stage(grid, name, data, progress, echo):
                ran.append(name)
    for name in ("evaluate", "report"):
        if run_stage(grid, name, data, progress, echo):
            ran.append(name)
    report = out / "report.md"
    return ExperimentResult(out=out, stages_run=tuple(ran),
                            report=report if report.exists() else None)


def _run_named(grid: Grid, todo: Sequence[PlannedStage], names: Sequence[str], old: Any,
               record: dict, data: Path, progress: bool, echo: Echo) -> ExperimentResult:
    """`--stage NAME …`: refuse (one line, nothing written) unless E/experiment.json is this
    grid's and every stage a named one needs is done; then run the named stages."""
    by_name = {s.name: s for s in todo}
    for n in names:
        if n not in by_name:
            raise FdInputError(f"--stage {n}: no such stage (planned: {', '.join(by_name)})")
    if old != record:
        raise FdInputError(f"--stage: {grid.out / RECORD} is not this grid's (run `fd experiment "
                           "run` without --stage first, with the same TOML, --data and "
                           "--max-steps)")
    for n in names:
        missing = [d for d in by_name[n].needs if not by_name[d].done and d not in names]
        if missing:
            raise FdInputError(f"--stage {n}: needs {missing[0]}, which is not done")
    _check_runs(grid, [grid.by_name[by_name[n].variant] for n in names
                       if by_name[n].kind == "train"])
    ran = [n for n in names if run_stage(grid, n, data, progress, echo)]
    report = grid.out / "report.md"
    return ExperimentResult(out=grid.out, stages_run=tuple(ran),
                            report=report if report.exists() else None)


def run_stage(grid: Grid, name: str, data: Path, progress: bool, echo: Echo) -> bool:
    """Run stage `name` of the grid unless done (saying so); returns whether it ran."""
    s = grid.stage(name)
    kind, _, vname = name.partition("-")
    if grid.state.done(s):
        rec = grid.state.get(name)
        if kind == "train":
            echo(f"  trained: {rec.get('steps')} steps")
        elif kind == "evaluate":
            echo(f"evaluated: {len(grid.current())} variant(s) in {grid.out / EVAL_DIR}")
        else:
            echo(f"report: {s.outputs[0]}" if kind == "report"
                 else f"  {_DONE[kind]}: {s.outputs[0]}")
        return False
    if s.key is None:
        if kind == "evaluate":
            echo("evaluate: nothing inferred yet")
            return False
        if kind == "report":
            return False
        raise FdInputError(f"stage {name}: a stage it reads is not done")
    fn = STAGES[kind]
    return grid.state.run(s, lambda: fn(grid, grid.by_name.get(vname), data, progress, echo))


_DONE = {"infer": "inferred", "baselines": "forecast", "track": "tracked"}


def planned_steps(v: Variant, data: str | None, max_steps: int | None) -> int | None:
    """epochs × ceil(train samples / batch size) of a futuredet-schema run (capped by
    --max-steps); None where it cannot be known without loading the data (trajectron)."""
    if v.family.schema != "futuredet" or data is None or not Path(data).is_dir():
        return None
    import pyarrow.compute as pc

    cfg = v.config
    try:
        split = Workspace(Path(data)).read("samples", columns=["split"]).column("split")
    except FdInputError:
        return None
    n = pc.sum(pc.equal(split, cfg["data"]["train_split"])).as_py() or 0
    total = cfg["train"]["epochs"] * math.ceil(n / cfg["train"]["batch_size"])
    return min(total, max_steps) if max_steps is not None else total
