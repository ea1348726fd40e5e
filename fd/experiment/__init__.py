"""`fd experiment`: a grid of training runs and decodings declared in a TOML file, trained,
inferred, evaluated together and reported, resumable at every stage.

The TOML (README "fd experiment" lists every key):

    [experiment]   name, split, classes, tables (results | breakdown | ablation), max_range_m,
                   bootstrap, seeds
    [base]         name, model, preset, set = {key = value, …}, baselines, tracks, k, seeds
    [variants.N]   model, preset, set, retrain, baselines, tracks, k, seeds

A variant of the base's config schema (`fd.families`: detector / futuredet / faf) applies its
`set` on top of the base's; a trajectron variant has its own config. A variant whose settings
differ from the base's in `futuredet.config.INFERENCE_KEYS` only (and `retrain` is false) is
decode-only: it infers with the base's trained run. `seeds = [0, 1]` trains a group one run
per seed, its members named `<variant>@s<seed>` (`resolve.expand_seeds`); the evaluation then
writes the groups' mean ± sd and two-level intervals (`pipeline.evaluate.seeds`).

Modules: `spec` (parsing, pure), `resolve` (variants and their seeds, pure), `plan` (the
stages, their outputs and keys: `plan`), `run` (`run_experiment`), `stage_functions` (each
stage's function), `report` (E/report.md), `status` (`experiment_status`). The stages use `pipeline.stages`.

Out folder E (a workspace of its own for `fd query -w E` and `fd report --workspace E`):
    experiment.json                 the resolved experiment (TOML text, configs, --max-steps)
    runs/<variant>/                 training runs (fd train's run folders; <variant>@s<seed>)
    detections/, predictions/, tracks/   the grid's tables, one file per variant
    methods/, method_settings/      what produced each method (`pipeline.methods`)
    eval/                           ONE evaluation of every current prediction (K = 1 and 5)
    report.md                       the tables the TOML names
    state/<stage>.json              each finished stage's key: a hash of its settings and of
                                    the keys of the stages it read (`pipeline.stages`)

A stage runs when its key differs from the one recorded (or its output is gone), so a rerun
after an interrupt continues, a completed grid reruns without writing a file, and a change
upstream (a decode setting, a longer --max-steps) redoes exactly the stages below it.
`fd experiment run --stage NAME` runs exactly one planned stage (its needs must be done), so
executors can run stages as separate jobs; each writes only its outputs and its state file.
"""

from __future__ import annotations

from fd.experiment.plan import PlannedStage, plan
from fd.experiment.resolve import Variant, resolve_experiment, select
from fd.experiment.run import ExperimentResult, prepare_grid, run_experiment
from fd.experiment.spec import ExperimentSpec, VariantSpec, load_experiment, parse_experiment
from fd.experiment.status import experiment_status
from futuredet.config import INFERENCE_KEYS

__all__ = ["INFERENCE_KEYS", "ExperimentResult", "ExperimentSpec", "PlannedStage", "Variant",
           "VariantSpec", "experiment_status", "load_experiment", "parse_experiment", "plan",
           "prepare_grid", "resolve_experiment", "run_experiment", "select"]
