"""Collision rejection: the footprints of the agents accepted so far, checked at 10 Hz.

A candidate collides when its footprint, inflated by INFLATE_M on every side, touches or
overlaps an accepted agent's (inflated likewise) at any checked time step.
"""

from __future__ import annotations

import numpy as np

from pipeline.geometry import bev_corners, rects_intersect

INFLATE_M = 0.3
CHECK_EVERY = 2  # sweeps (at SWEEP_HZ = 20) per checked time step


def footprint_corners(x, y, yaw, w, l) -> np.ndarray:
    """(N,) centres (m), yaw (rad) and sizes (m; or scalars) → (N, 4, 2) inflated corners."""
    return bev_corners(x, y, w + 2 * INFLATE_M, l + 2 * INFLATE_M, yaw)


class Footprints:
    """Accepted agents' centres and yaw at the checked time steps, and their sizes."""

    def __init__(self, n_sweeps: int):
        self.idx = np.arange(0, n_sweeps, CHECK_EVERY)
        self.x = np.zeros((0, len(self.idx)))
        self.y = np.zeros((0, len(self.idx)))
        self.yaw = np.zeros((0, len(self.idx)))
        self.wl = np.zeros((0, 2))

    def collides(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, w: float, l: float) -> bool:
        """Whether an agent at x, y, yaw (n_sweeps,) of size w × l (m) collides with one added."""
        if len(self.x) == 0:
            return False
        x, y, yaw = x[self.idx], y[self.idx], yaw[self.idx]
        # bounding circles first: only pairs (agent, step) that can touch get the exact test
        r = 0.5 * np.hypot(w, l) + 0.5 * np.hypot(self.wl[:, 0], self.wl[:, 1]) + 2 * INFLATE_M
        near = np.hypot(self.x - x, self.y - y) < r[:, None]
        if not near.any():
            return False
        ki, ti = np.nonzero(near)
        a = footprint_corners(x[ti], y[ti], yaw[ti], w, l)
        b = footprint_corners(self.x[ki, ti], self.y[ki, ti], self.yaw[ki, ti],
                              self.wl[ki, 0], self.wl[ki, 1])
        return bool(rects_intersect(a, b).any())

    def add(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, w: float, l: float) -> None:
        """Add an agent at x, y, yaw (n_sweeps,) of size w × l (m)."""
        self.x = np.vstack([self.x, x[self.idx][None]])
        self.y = np.vstack([self.y, y[self.idx][None]])
        self.yaw = np.vstack([self.yaw, yaw[self.idx][None]])
        self.wl = np.vstack([self.wl, [[w, l]]])
