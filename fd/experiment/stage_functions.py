"""The functions of the grid's stages (`fd.experiment.plan`): train, infer, run-baselines,
track, evaluate, report; each writes its stage's outputs and records E's methods rows."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from fd.experiment.plan import CHECKPOINT, EVAL_DIR, Grid
from fd.experiment.report import report_text
from fd.experiment.resolve import Variant
from pipeline.classes import KS
from pipeline.errors import FdInputError
from pipeline.io import write_bytes_atomic
from pipeline.methods import Provenance
from pipeline.stages import records_here

Echo = Callable[[str], None]


def _provenance(grid: Grid, v: Variant) -> Provenance:
    """The stage functions record E's methods rows with the grid's labels."""
    if not v.seeded:
        return Provenance(root=grid.out, prefix="experiment ", experiment=grid.spec.name,
                          variant=v.name, role=v.role)
    methods = v.evaluated + (v.name, Grid.tracks_method(v))
    return Provenance(root=grid.out, prefix="experiment ", experiment=grid.spec.name,
                      variant=v.group_name, role=v.role, seed=v.seed,
                      groups=tuple((m, v.group_of(m)) for m in dict.fromkeys(methods)))


def _train(grid: Grid, v: Variant, data: Path, progress: bool, echo: Echo) -> dict:
    from pipeline.methods import training_record

    run = grid.run_dir(v)
    resume = (run / CHECKPOINT).is_file()
    echo(f"  train → {run}" + (" (resuming)" if resume else "")
         + (f", --max-steps {grid.max_steps}" if grid.max_steps is not None else ""))
    fam = v.family
    r = fam.train(None if resume else fam.config_from_json(v.config), data, run, resume=resume,
                  max_steps=grid.max_steps, progress=progress)
    if r.interrupted:
        raise KeyboardInterrupt
    if not records_here():
        return {}  # rank 0 reads and records the run
    steps, wall = training_record(run)
    echo(f"  trained: {steps} steps")
    return {"steps": steps, "wall_s": wall, "max_steps": grid.max_steps}


def _infer(grid: Grid, v: Variant, data: Path, progress: bool, echo: Echo) -> None:
    run, out = grid.run_dir(v), grid.output(v)
    fam = v.family
    if fam.reads_tracks:
        det = grid.by_name[v.spec.tracks]
        fam.infer(run, data, out, split=grid.spec.split, method=v.name,
                  tracks=grid.tracks_path(det), k=v.spec.k, provenance=_provenance(grid, v))
    else:
        r = fam.infer(run, data, out, split=grid.spec.split, method=v.name,
                      overrides=v.inference, progress=False, provenance=_provenance(grid, v))
        # the run's config with the variant's inference keys
        if fam.read_settings(r.config) != fam.read_settings(v.config):
            raise FdInputError(f"variant {v.name}: {run} does not hold its settings")
    echo(f"  inferred → {out}")


def _baselines(grid: Grid, v: Variant, data: Path, progress: bool, echo: Echo) -> None:
    from baselines.constant import BaselineConfig, parse_baselines, write_baselines

    out, det = grid.final_output(v), grid.output(v)
    config = BaselineConfig()
    write_baselines(data, str(det), parse_baselines(",".join(v.spec.baselines)), out=out,
                    split=grid.spec.split, config=config, provenance=_provenance(grid, v))
    echo(f"  forecast ({', '.join(v.spec.baselines)}) → {out}")


def _track(grid: Grid, det: Variant, data: Path, progress: bool, echo: Echo) -> None:
    from baselines.tracking import TrackerConfig, write_tracks

    out = grid.tracks_path(det)
    cfg = TrackerConfig()
    write_tracks(data, str(grid.output(det)), out=out, split=grid.spec.split,
                 method=grid.tracks_method(det), config=cfg, provenance=_provenance(grid, det))
    echo(f"  tracked → {out}")


def _evaluate(grid: Grid, _v: None, data: Path, progress: bool, echo: Echo) -> dict:
    import pyarrow as pa

    from pipeline.evaluate import evaluate_workspace
    from pipeline.evaluate.bootstrap import TooFewClusters
    from pipeline.evaluate.config import make_bootstrap
    from pipeline.evaluate.predictions import read_predictions
    from pipeline.schemas import listed_sample_tokens, with_covered_samples

    current = grid.current()
    out = grid.out / EVAL_DIR
    tables = [read_predictions(grid.final_output(v)) for v, _ in current]
    covered = {t for tab in tables for t in listed_sample_tokens(tab)}
    table = with_covered_samples(pa.concat_tables(
        [t.replace_schema_metadata(None) for t in tables], promote_options="default"), covered)
    echo(f"evaluate {len(current)} variant(s), K = {', '.join(map(str, KS))} → {out}")
    settings = {"split": grid.spec.split, "classes": grid.spec.classes, "ks": KS,
                "max_range_m": grid.spec.max_range_m, "out": out,
                "seed_groups": grid.seed_groups(current) or None}
    boot = make_bootstrap(grid.spec.bootstrap)
    try:
        evaluate_workspace(data, table, bootstrap=boot, **settings)
    except TooFewClusters as exc:  # a tiny world: the metrics without intervals
        echo(f"  no intervals ({exc})")
        evaluate_workspace(data, table, **settings)
    return {"methods": sorted(m for v, _ in current for m in v.evaluated)}


def _report(grid: Grid, _v: None, data: Path, progress: bool, echo: Echo) -> None:
    path = grid.out / "report.md"
    write_bytes_atomic(report_text(grid, grid.state.get("evaluate")["methods"]).encode(), path)
    echo(f"report → {path}")


STAGES = {"train": _train, "infer": _infer, "baselines": _baselines, "track": _track,
           "evaluate": _evaluate, "report": _report}
