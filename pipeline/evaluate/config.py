"""Evaluation settings: profiles, per-class thresholds, the frozen config of one evaluation."""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.classes import CLASSES, KS
from pipeline.errors import FdInputError
from pipeline.schemas import HORIZON_STEPS, MAX_BOXES_PER_SAMPLE, ObjectClass

ALL, MEAN = "all", "mean"  # subclass values of metrics rows besides the motion subclasses


class Profile(str, enum.Enum):
    """`paper`: the paper's protocol. `reference`: the public reference code's deviations
    (docs/metric.md "Profiles")."""

    PAPER = "paper"
    REFERENCE = "reference"


class IncompleteFuture(str, enum.Enum):
    """What happens to GT whose future is shorter than the horizon."""

    IGNORE = "ignore"  # matchable, but a prediction matched to it is neither TP nor FP
    DROP = "drop"  # removed before matching (a prediction on it becomes a false positive)


class TopKRule(str, enum.Enum):
    """How K hypotheses of one detection are reduced to the one that is evaluated."""

    BEST_FDE_AFTER_MATCH = "best_fde_after_match"  # paper: match at t, then min FDE of top K
    # reference: choose before matching, gated (docs/metric.md "Reference top-K")
    REFERENCE_GATED = "reference_gated"


@dataclass(frozen=True)
class ClassConfig:
    """Thresholds of one class. Current threshold i is paired with final threshold i."""

    name: ObjectClass
    current_thresholds_m: tuple[float, ...]
    final_thresholds_m: tuple[float, ...]
    range_m: float  # GT / predictions at ≥ this BEV distance from the ego are dropped
    topk_gate_current_m: float  # reference profile's K > 1 gate (current frame)
    topk_gate_final_m: float  # reference profile's K > 1 gate (final step)


# 10,000 resamples put the 2.5 % quantile's own Monte-Carlo error far below any difference a
# benchmark reports; the time grows linearly (B = 1000 at nuScenes-val size: benchmarks/
# evaluate.py --bootstrap), so larger B only costs.
MAX_RESAMPLES = 10_000
MAX_SEED = 2 ** 32 - 1


class BootstrapUnit(str, enum.Enum):
    """What is resampled: whole scenes, or contiguous segments of a scene's keyframes."""

    SCENE = "scene"
    SEGMENT = "segment"


@dataclass(frozen=True)
class BootstrapConfig:
    """`fd evaluate --bootstrap B --bootstrap-unit U --segment-length N --seed S`."""

    resamples: int
    # segment: the unit whose 95 % intervals covered nearest 95 % (docs/results/uncertainty.md)
    unit: BootstrapUnit = BootstrapUnit.SEGMENT
    segment_length: int = 8  # keyframes per segment (unit segment; 1 = single keyframes)
    seed: int = 0
    level: float = 0.95


def make_bootstrap(resamples: int, unit: BootstrapUnit | str = BootstrapUnit.SEGMENT,
                   segment_length: int = 8, seed: int = 0) -> BootstrapConfig | None:
    """The validated config (None for resamples = 0: off). Raises FdInputError."""
    for name, v in (("--bootstrap", resamples), ("--segment-length", segment_length),
                    ("--seed", seed)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise FdInputError(f"{name} must be an integer, got {v!r}")
    if resamples == 0:
        return None
    if not 2 <= resamples <= MAX_RESAMPLES:
        raise FdInputError(f"--bootstrap must be 0 (off) or 2 … {MAX_RESAMPLES} resamples, "
                           f"got {resamples}")
    try:
        unit = BootstrapUnit(unit)
    except ValueError as exc:
        raise FdInputError(f"unknown --bootstrap-unit {unit!r}; known: scene, segment") from exc
    if segment_length < 1:
        raise FdInputError(f"--segment-length must be ≥ 1 keyframe, got {segment_length}")
    if not 0 <= seed <= MAX_SEED:
        raise FdInputError(f"--seed must be in 0 … {MAX_SEED}, got {seed}")
    return BootstrapConfig(int(resamples), unit, int(segment_length), int(seed))


@dataclass(frozen=True)
class EvalConfig:
    """Resolved evaluation settings (saved beside every result)."""

    profile: Profile
    classes: tuple[ClassConfig, ...]
    ks: tuple[int, ...] = KS
    horizon_steps: int = HORIZON_STEPS
    incomplete_future: IncompleteFuture = IncompleteFuture.IGNORE
    # reference: a GT counts only with this many later annotations (t + horizon + 1)
    min_annotations_after: int = 0
    topk_rule: TopKRule = TopKRule.BEST_FDE_AFTER_MATCH
    max_boxes_per_sample: int = MAX_BOXES_PER_SAMPLE
    min_recall: float = 0.1
    min_precision: float = 0.1
    recall_points: int = 101
    miss_threshold_m: float = 2.0
    displacement_recalls: tuple[float, ...] = (0.6, 0.9)
    min_points: int = 1  # GT with fewer lidar + radar points is dropped
    bootstrap: BootstrapConfig | None = None  # cluster-bootstrap intervals; None: off

    def class_config(self, name: str) -> ClassConfig:
        for c in self.classes:
            if c.name.value == name:
                return c
        raise KeyError(name)


_CAR = {"current": (0.5, 1.0, 2.0, 4.0), "final": (1.0, 2.0, 4.0, 8.0), "range": 50.0}
_PED_PAPER = {"current": (0.125, 0.25, 0.5, 1.0), "final": (0.25, 0.5, 1.0, 2.0), "range": 40.0}
_PED_REFERENCE = {"current": (0.5, 1.0, 2.0, 4.0), "final": (0.25, 0.5, 1.0, 2.0), "range": 40.0}


# Top-K beyond this is no forecasting benchmark (the paper reports K = 1, 5), and the (n, K)
# candidate arrays grow with K: K = 20,000 took 9.4 GB.
MAX_K = 100


def check_max_range(value: object, name: str = "--max-range-m") -> float | None:
    """`value` as a range cap in metres (None: no cap). Raises FdInputError naming `name`
    unless it is a finite number > 0."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or value <= 0:
        raise FdInputError(f"{name} must be a finite number of metres > 0, got {value!r}")
    return float(value)


def make_config(profile: Profile | str = Profile.PAPER,
                classes: Sequence[str] = CLASSES,
                ks: Sequence[int] = KS, horizon_steps: int = HORIZON_STEPS,
                max_range_m: float | None = None, bootstrap: BootstrapConfig | None = None) -> EvalConfig:
    """The frozen config of a profile. `max_range_m` caps every class's range (m; None: the
    class ranges, 50 car / 40 pedestrian). Raises FdInputError for unknown names or bad
    values. `bootstrap`: a `BootstrapConfig` (or None: no intervals)."""
    try:
        profile = Profile(profile)
    except ValueError as exc:
        raise FdInputError(f"unknown profile {profile!r}; known: paper, reference") from exc
    if not 0 <= horizon_steps <= HORIZON_STEPS:
        raise FdInputError(f"--horizon-steps must be in 0..{HORIZON_STEPS}, got {horizon_steps}")
    max_range_m = check_max_range(max_range_m)
    ks = tuple(sorted({int(k) for k in ks}))
    if not ks or ks[0] < 1 or ks[-1] > MAX_K:
        raise FdInputError(f"--k values must be in 1..{MAX_K}, got {list(ks)}")
    names = []
    for c in classes:
        try:
            names.append(ObjectClass(c))
        except ValueError as exc:
            raise FdInputError(f"unknown class {c!r}; known: "
                               f"{', '.join(o.value for o in ObjectClass)}") from exc
    if not names:
        raise FdInputError("no class to evaluate")
    out = []
    for name in dict.fromkeys(names):
        if name is ObjectClass.CAR:
            spec = _CAR
        else:
            spec = _PED_PAPER if profile is Profile.PAPER else _PED_REFERENCE
        range_m = spec["range"] if max_range_m is None else min(spec["range"], max_range_m)
        out.append(ClassConfig(name, spec["current"], spec["final"], range_m,
                               topk_gate_current_m=spec["current"][0],
                               topk_gate_final_m=spec["final"][0]))
    if profile is Profile.PAPER:
        return EvalConfig(profile, tuple(out), ks, horizon_steps, bootstrap=bootstrap)
    return EvalConfig(profile, tuple(out), ks, horizon_steps, bootstrap=bootstrap,
                      incomplete_future=IncompleteFuture.DROP,
                      min_annotations_after=horizon_steps + 1 if horizon_steps > 0 else 0,
                      topk_rule=TopKRule.REFERENCE_GATED)
