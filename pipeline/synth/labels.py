"""Labelling of a simulated scene: which agents are annotated at which keyframes, and the
motion subclasses that `fd prepare` derives from those annotations (the simulation's own
account of its motion mix, without writing or reading a dataset)."""

from __future__ import annotations

import numpy as np

from pipeline.geometry import box_velocity, motion_subclass
from pipeline.schemas import HORIZON_STEPS, KEYFRAME_STEP_S
from pipeline.synth.agents import CAR, Agents
from pipeline.synth.config import KEYFRAME_EVERY, SynthConfig


def annotated_keyframes(agents: Agents, config: SynthConfig) -> np.ndarray:
    """(N, K) bool: agent n is annotated at keyframe k — from its first to its last keyframe
    within `annotation_range_m` of the ego (contiguous, so the annotation chain has no gaps).
    The ego itself is never annotated."""
    kf = np.arange(0, config.n_sweeps, KEYFRAME_EVERY)
    d = np.hypot(agents.x[:, kf] - agents.x[0, kf], agents.y[:, kf] - agents.y[0, kf])
    inside = d <= config.annotation_range_m
    inside[0] = False
    idx = np.arange(len(kf))
    first = np.where(inside.any(1), np.argmax(inside, 1), len(kf))
    last = np.where(inside.any(1), len(kf) - 1 - np.argmax(inside[:, ::-1], 1), -1)
    return (idx[None] >= first[:, None]) & (idx[None] <= last[:, None])


def annotation_velocity(x: np.ndarray, y: np.ndarray, annotated: np.ndarray) -> np.ndarray:
    """(N, K) keyframe centres (m) and the annotated mask → (N, K, 2) velocity in m/s, as
    nuscenes-devkit's `box_velocity` gives it over the annotation chains
    (`pipeline.geometry.box_velocity`, keyframes KEYFRAME_STEP_S apart)."""
    n, k = x.shape
    row = np.arange(n * k).reshape(n, k)
    has_prev = np.zeros((n, k), bool)
    has_prev[:, 1:] = annotated[:, :-1]
    has_next = np.zeros((n, k), bool)
    has_next[:, :-1] = annotated[:, 1:]
    prev = np.where(has_prev, row - 1, -1).reshape(-1)
    next_ = np.where(has_next, row + 1, -1).reshape(-1)
    t_s = np.tile(np.arange(k) * KEYFRAME_STEP_S, n)
    xy = np.stack([x.reshape(-1), y.reshape(-1)], 1)
    return box_velocity(xy, t_s, prev, next_).reshape(n, k, 2)


def keyframe_subclasses(agents: Agents, annotated: np.ndarray, kind: int = CAR) -> np.ndarray:
    """Motion subclass of every complete 3 s window (keyframes t … t+6, all annotated) of the
    agents of `kind`, by `pipeline.geometry.motion_subclass` on the boxes at t and t+6 with
    the annotation velocity at t. Returns (W,) object array of Subclass values."""
    kf = np.arange(0, agents.x.shape[1], KEYFRAME_EVERY)
    x, y, yaw = agents.x[:, kf], agents.y[:, kf], agents.yaw[:, kf]
    k = x.shape[1]
    sel = agents.kind == kind
    a, t = np.nonzero(annotated[:, : k - HORIZON_STEPS] & annotated[:, HORIZON_STEPS:]
                      & sel[:, None])
    if len(a) == 0:
        return np.zeros(0, dtype=object)
    v = annotation_velocity(x, y, annotated)[a, t]
    w, l = agents.size[a, 0], agents.size[a, 1]
    last = t + HORIZON_STEPS
    return motion_subclass((x[a, t], y[a, t], w, l, yaw[a, t]),
                           (x[a, last], y[a, last], w, l, yaw[a, last]), v[:, 0], v[:, 1],
                           HORIZON_STEPS * KEYFRAME_STEP_S)
