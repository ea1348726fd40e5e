"""Longitudinal motion along a path: a speed controller with bounded acceleration and a
curvature speed limit, integrated for all agents of a scene at once.

Cars accelerate at ≤ 2 m/s² and brake at ≤ 3.5 m/s²; the speed limit keeps the lateral
acceleration v²·κ ≤ 2 m/s², so the yaw rate v·κ stays bounded. A stop line makes an agent
brake to a stop, wait, and go again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.config import SWEEP_HZ
from pipeline.synth.paths import DS_M, Path

A_ACC_CAR, A_BRAKE_CAR, A_LAT_CAR = 2.0, 3.5, 2.0  # m/s²
A_ACC_PED, A_BRAKE_PED, A_LAT_PED = 0.8, 1.2, 1.0
A_PLAN = 1.5  # deceleration the speed-limit profile plans with (< A_BRAKE: margin)
JUNCTION_SPEED_MPS = 5.0
TAU_S = 0.4  # speed controller time constant
SUBSTEPS = 2  # integration steps per sweep


@dataclass(frozen=True)
class Drive:
    """Longitudinal behaviour of one moving agent (m/s, s, m)."""

    v_cruise: float
    v_after: float  # cruise speed after t_change
    t_change: float
    stop_s: float  # arc length of a stop line (inf: none)
    wait_s: float
    a_acc: float
    a_brake: float
    a_lat: float
    v_start: float


def _speed_limit(path: Path, a_lat: float, junction_speed: float | None) -> np.ndarray:
    v = np.sqrt(a_lat / np.maximum(np.abs(path.curvature), 1e-6))
    if junction_speed is not None:
        v = np.where(path.junction, np.minimum(v, junction_speed), v)
    v = np.minimum(v, 30.0)
    # backward pass: can always brake at A_PLAN to the limit ahead:
    # v²[k] ≤ min_j≥k (v²[j] + 2 A_PLAN DS (j − k))
    c = 2.0 * A_PLAN * DS_M
    j = np.arange(len(v), dtype=np.float64)
    out = np.minimum.accumulate((v * v + c * j)[::-1])[::-1] - c * j
    return np.sqrt(out)


def simulate(paths: list[Path], drives: list[Drive], n_sweeps: int,
             junction_speed: float | None) -> tuple[np.ndarray, ...]:
    """Integrate all agents at SWEEP_HZ × SUBSTEPS → x, y, yaw, speed (N, n_sweeps)."""
    n = len(paths)
    if n == 0:
        z = np.zeros((0, n_sweeps))
        return z, z, z, z
    m = max(len(p.xy) for p in paths)
    vlim = np.zeros((n, m))
    px, py, ph = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m))
    last = np.array([len(p.xy) - 1 for p in paths])
    for k, (p, d) in enumerate(zip(paths, drives)):
        vlim[k, :len(p.xy)] = _speed_limit(p, d.a_lat, junction_speed)
        px[k, :len(p.xy)], py[k, :len(p.xy)], ph[k, :len(p.xy)] = p.xy[:, 0], p.xy[:, 1], p.heading
    g = lambda name: np.array([getattr(d, name) for d in drives])
    v_cruise, v_after, t_change = g("v_cruise"), g("v_after"), g("t_change")
    stop_s, wait_s, a_acc, a_brake = g("stop_s"), g("wait_s"), g("a_acc"), g("a_brake")
    s = np.zeros(n)
    v = np.minimum(g("v_start"), vlim[:, 0])
    waited = np.zeros(n)
    released = ~np.isfinite(stop_s)
    dt = 1.0 / (SWEEP_HZ * SUBSTEPS)
    rows = np.arange(n)
    S, V = np.zeros((n, n_sweeps)), np.zeros((n, n_sweeps))
    V[:, 0] = v
    t = 0.0
    for step in range(1, n_sweeps):
        for _ in range(SUBSTEPS):
            k = np.minimum((s / DS_M).astype(np.int64), last)
            cap = vlim[rows, k]
            to_stop = np.maximum(stop_s - s, 0.0)
            cap = np.where(released, cap, np.minimum(cap, np.sqrt(2.0 * A_PLAN * to_stop)))
            want = np.minimum(np.where(t < t_change, v_cruise, v_after), cap)
            a = np.clip((want - v) / TAU_S, -a_brake, a_acc)
            at_stop = ~released & (to_stop < 1.5) & (v < 0.05)
            waited += np.where(at_stop, dt, 0.0)
            released |= waited >= wait_s
            v_new = np.maximum(v + a * dt, 0.0)
            s = np.minimum(s + 0.5 * (v + v_new) * dt, last * DS_M)
            v = v_new
            t += dt
        S[:, step], V[:, step] = s, v
    k = np.minimum(S / DS_M, (last - 1)[:, None])
    k0 = k.astype(np.int64)
    f = k - k0
    r = rows[:, None]
    xs, ys, yaws = (src[r, k0] * (1 - f) + src[r, k0 + 1] * f for src in (px, py, ph))
    speeds = V
    return xs, ys, yaws, speeds
