"""Forecasting AP and friends (paper §3 and appendix; docs/metric.md): `fd evaluate`.

Pipeline: ground truth and predictions → per (method, class) greedy current-frame matching
in descending detection score (vectorised over samples, one "round" per score rank) → top-K
hypothesis choice → AP_det / AP_f / ADE / FDE / MR per threshold, K and motion subclass.

Modules, in the order data flows through them:
- `config`: profiles, per-class thresholds, the frozen `EvalConfig`.
- `ground_truth`: `Samples` and `GroundTruth` from the workspace tables.
- `predictions`: reading and validating a `predictions` table into `Hypotheses`.
- `matching`: greedy centre-distance matching and the reference code's gated top-K choice.
- `matches`: the per-match arrays (`MatchPart`) and the `matches` table and file.
- `metrics`: AP, displacement errors at / over recall, the metrics rows of a class.
- `result`: `EvalResult` and the stage `Timings`.
- `driver`: `evaluate` and `evaluate_workspace`.
"""

from pipeline.evaluate.config import (
    ALL,
    MEAN,
    ClassConfig,
    EvalConfig,
    IncompleteFuture,
    Profile,
    TopKRule,
    make_config,
)
from pipeline.evaluate.driver import evaluate, evaluate_workspace
from pipeline.evaluate.ground_truth import GroundTruth, Samples
from pipeline.evaluate.matches import MatchPart, MatchParts, write_matches
from pipeline.evaluate.matching import greedy_match
from pipeline.evaluate.metrics import (
    average_precision,
    displacement_at_recall,
    displacement_avg_recall,
)
from pipeline.evaluate.predictions import Hypotheses, load_hypotheses, read_predictions
from pipeline.evaluate.result import EvalResult, Timings

__all__ = [
    "ALL",
    "MEAN",
    "ClassConfig",
    "EvalConfig",
    "EvalResult",
    "GroundTruth",
    "Hypotheses",
    "IncompleteFuture",
    "MatchPart",
    "MatchParts",
    "Profile",
    "Samples",
    "Timings",
    "TopKRule",
    "average_precision",
    "displacement_at_recall",
    "displacement_avg_recall",
    "evaluate",
    "evaluate_workspace",
    "greedy_match",
    "load_hypotheses",
    "make_config",
    "read_predictions",
    "write_matches",
]
