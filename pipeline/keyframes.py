""""k keyframes later": the time from a keyframe to the k-th next keyframe of its scene.

One rule for the evaluator (subclass of predicted trajectories) and the baselines (where a
constant-velocity forecast is at step k): follow `next_token` k times; where the scene ends
first, the nominal spacing `KEYFRAME_STEP_S` × k stands in (docs/metric.md "Keyframe
offsets").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.schemas import HORIZON_STEPS, KEYFRAME_STEP_S


def next_indices(tokens: Sequence[str], next_tokens: Sequence[str | None]) -> np.ndarray:
    """(S,) int64 index into `tokens` of each sample's next keyframe; −1 where `next_token` is
    empty, NULL or not among `tokens` (the end of a scene)."""
    pos = {t: i for i, t in enumerate(tokens)}
    return np.array([pos.get(t, -1) if t else -1 for t in next_tokens], np.int64)


def keyframe_offsets(next_idx: np.ndarray, timestamp_us: np.ndarray,
                     steps: int = HORIZON_STEPS, step_s: float = KEYFRAME_STEP_S
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Seconds from every sample to its next `steps` keyframes.

    next_idx: (S,) as `next_indices`; timestamp_us: (S,) int64. Returns dt_s (S, steps + 1)
    float64 and real (S, steps + 1) bool: dt_s[i, k] = (timestamp of the k-th next keyframe −
    timestamp of i) / 1e6 where that keyframe exists (real), else `step_s` · k.
    """
    next_idx = np.asarray(next_idx, np.int64)
    ts = np.asarray(timestamp_us, np.int64)
    n = next_idx.size
    dt = np.zeros((n, steps + 1))
    real = np.zeros((n, steps + 1), bool)
    real[:, 0] = True
    cur = np.arange(n)
    for k in range(1, steps + 1):
        cur = np.where(cur >= 0, next_idx[np.maximum(cur, 0)], -1)
        ok = cur >= 0
        dt[:, k] = np.where(ok, (ts[np.maximum(cur, 0)] - ts) / 1e6, k * step_s)
        real[:, k] = ok
    return dt, real
