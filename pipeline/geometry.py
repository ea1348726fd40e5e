"""Box geometry in the bird's-eye view: corners, rotated IoU, and the motion-subclass rule.

Boxes follow nuScenes: centre (x, y), size w (across), l (along the heading), yaw about +z.
"""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.schemas import Subclass


def bev_corners(x, y, w, l, yaw) -> np.ndarray:
    """(N,) arrays → (N, 4, 2) BEV corners, counter-clockwise, in metres."""
    x, y, w, l, yaw = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (x, y, w, l, yaw))
    c, s = np.cos(yaw), np.sin(yaw)
    # local (along, across) offsets of the 4 corners
    dl = np.array([0.5, -0.5, -0.5, 0.5])[None, :] * l[:, None]
    dw = np.array([0.5, 0.5, -0.5, -0.5])[None, :] * w[:, None]
    cx = x[:, None] + dl * c[:, None] - dw * s[:, None]
    cy = y[:, None] + dl * s[:, None] + dw * c[:, None]
    return np.stack([cx, cy], axis=-1)


def bev_polygons(x, y, w, l, yaw) -> np.ndarray:
    """(N,) arrays → (N,) shapely polygons."""
    return shapely.polygons(bev_corners(x, y, w, l, yaw))


def bev_iou(a: tuple, b: tuple) -> np.ndarray:
    """Element-wise rotated BEV IoU of boxes a[i] and b[i].

    a, b: tuples (x, y, w, l, yaw) of (N,) arrays. Returns (N,) IoU in [0, 1].
    """
    pa_, pb_ = bev_polygons(*a), bev_polygons(*b)
    inter = shapely.area(shapely.intersection(pa_, pb_))
    union = shapely.area(pa_) + shapely.area(pb_) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou


def bev_overlaps(a: tuple, b: tuple) -> np.ndarray:
    """Element-wise: do rotated BEV boxes a[i] and b[i] overlap with positive area?

    Equivalent to `bev_iou(a, b) > 0` (touching boxes do not overlap), computed exactly with the
    separating-axis test on the 4 edge normals; (N,) bool. Fully vectorised, no shapely.
    """
    ca, cb = bev_corners(*a), bev_corners(*b)  # (N, 4, 2)
    ya, yb = (np.asarray(t[4], dtype=np.float64).reshape(-1) for t in (a, b))
    axes = np.stack([np.stack([np.cos(y), np.sin(y)], -1) for y in (ya, ya + np.pi / 2, yb, yb + np.pi / 2)],
                    axis=1)  # (N, 4 axes, 2)
    pa_ = np.einsum("nkd,ncd->nkc", axes, ca)  # (N, 4 axes, 4 corners)
    pb_ = np.einsum("nkd,ncd->nkc", axes, cb)
    overlap = np.minimum(pa_.max(-1), pb_.max(-1)) - np.maximum(pa_.min(-1), pb_.min(-1))
    # rounding in the projections must not turn touching boxes into overlapping ones
    scale = np.maximum(np.abs(ca).max(axis=(1, 2)), np.abs(cb).max(axis=(1, 2)))[:, None]
    return (overlap > 1e-12 * np.maximum(scale, 1.0)).all(axis=1)


def motion_subclass(first: tuple, last: tuple, vx, vy, dt_s) -> np.ndarray:
    """Motion subclass of N trajectories (paper appendix; BRIEF §2).

    first, last: (x, y, w, l, yaw) tuples of (N,) arrays, the step-0 and final-step boxes.
    vx, vy: (N,) first-box velocity in m/s; NaN counts as zero. dt_s: (N,) or scalar seconds
    between the first and last box. Returns (N,) object array of Subclass values:
    IoU(first, last) > 0 → static; else IoU(first shifted by v·dt, last) > 0 → linear;
    else non-linear. The shifted box keeps the first box's size and yaw.
    """
    fx, fy, fw, fl, fyaw = (np.asarray(a, dtype=np.float64).reshape(-1) for a in first)
    vx = np.nan_to_num(np.asarray(vx, dtype=np.float64).reshape(-1), nan=0.0)
    vy = np.nan_to_num(np.asarray(vy, dtype=np.float64).reshape(-1), nan=0.0)
    dt = np.broadcast_to(np.asarray(dt_s, dtype=np.float64), fx.shape)
    static = bev_overlaps((fx, fy, fw, fl, fyaw), last)
    shifted = (fx + vx * dt, fy + vy * dt, fw, fl, fyaw)
    linear = bev_overlaps(shifted, last)
    out = np.full(fx.shape, Subclass.NONLINEAR.value, dtype=object)
    out[linear] = Subclass.LINEAR.value
    out[static] = Subclass.STATIC.value
    return out


def yaw_from_quaternion(qw, qx, qy, qz) -> np.ndarray:
    """Yaw about +z (rad) of (N,) quaternions, as nuScenes `Quaternion.yaw_pitch_roll[0]`."""
    qw, qx, qy, qz = (np.asarray(a, dtype=np.float64) for a in (qw, qx, qy, qz))
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def quaternion_matrix(qw, qx, qy, qz) -> np.ndarray:
    """(N,) unit quaternions → (N, 3, 3) rotation matrices."""
    qw, qx, qy, qz = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (qw, qx, qy, qz))
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.stack([
        np.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)], -1),
        np.stack([2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)], -1),
        np.stack([2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)], -1),
    ], axis=-2)


def rigid(rotation: np.ndarray, translation) -> np.ndarray:
    """(N, 3, 3) rotations and (N, 3) translations → (N, 4, 4) homogeneous transforms."""
    rotation = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    out = np.zeros((rotation.shape[0], 4, 4))
    out[:, :3, :3] = rotation
    out[:, :3, 3] = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    out[:, 3, 3] = 1.0
    return out
