"""Forecasting baselines that turn a `detections` table into a `predictions` table."""

from baselines.constant import (
    Baseline,
    BaselineConfig,
    baseline_method_name,
    run_baselines,
    write_baselines,
)

__all__ = [
    "Baseline", "BaselineConfig", "baseline_method_name", "run_baselines",
    "write_baselines",
]
