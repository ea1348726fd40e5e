"""`fd experiment status`: per variant, trained / inferred / evaluated, from E's state."""

from __future__ import annotations

from pathlib import Path

from fd.experiment.plan import CHECKPOINT, RECORD, Grid
from fd.experiment.resolve import resolve_experiment
from fd.experiment.run import planned_steps, position
from fd.experiment.spec import ExperimentSpec
from pipeline.io import read_json


def experiment_status(spec: ExperimentSpec, out: Path) -> list[dict[str, str]]:
    """Per variant: trained (steps / planned, or the run it shares), inferred and evaluated
    (yes / no / stale: done for other settings). Reads E only; writes nothing."""
    out = Path(out)
    variants = resolve_experiment(spec)
    record = read_json(out / RECORD, "experiment record") if (out / RECORD).is_file() else {}
    max_steps = record.get("max_steps") if isinstance(record, dict) else None
    grid = Grid(spec, variants, out, max_steps)
    ev = grid.state.get("evaluate") or {}
    current = grid.current()
    evaluated = {v.name for v, _ in current}
    ev_key = grid.evaluate(current).key
    rows = []
    for v in variants:
        owner = grid.by_name[v.run]
        run = grid.run_dir(v)
        if not v.trains:
            trained = f"run of {v.run}"
        elif (run / CHECKPOINT).is_file():
            done = grid.trained(owner)
            # a finished training's record holds its steps; only an unfinished one's checkpoint
            # is read (which loads torch, ≈ 2 s)
            steps = done["steps"] if done is not None and "steps" in done else \
                position(run)["global_step"]
            total = planned_steps(v, record.get("data") if isinstance(record, dict) else None,
                                   max_steps)
            trained = f"{steps}/{total if total is not None else '?'}" \
                + (" done" if done is not None else "")
        else:
            trained = "no"
        final = grid.final_stage(v)
        if v.name in evaluated:
            inferred = "yes"
        elif grid.state.get(final) is not None:
            inferred = "stale"
        else:
            inferred = "no"
        is_eval = v.name in evaluated and ev.get("key") == ev_key and \
            all(m in ev.get("methods", []) for m in v.evaluated)
        rows.append({"variant": v.name, "role": v.role, "model": v.model, "trained": trained,
                     "inferred": inferred, "evaluated": "yes" if is_eval else "no"})
    return rows


