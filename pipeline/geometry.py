"""Box geometry in the bird's-eye view: corners, rotated IoU, overlap tests, the
motion-subclass rule and nuscenes-devkit's box velocity; quaternions and rigid transforms.

Boxes follow nuScenes: centre (x, y), size w (across), l (along the heading), yaw about +z.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from pipeline.schemas import SUBCLASSES

VELOCITY_MAX_TIME_DIFF_S = 1.5  # as nuscenes-devkit NuScenes.box_velocity


def bev_corners(x, y, w, l, yaw) -> np.ndarray:
    """(N,) arrays (or scalars, broadcast) → (N, 4, 2) BEV corners, counter-clockwise, in
    metres: front-left, rear-left, rear-right, front-right."""
    x, y, w, l, yaw = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64).reshape(-1) for a in (x, y, w, l, yaw)))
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


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rotated BEV boxes a[i], b[i] overlap with positive area (⇔ IoU > 0).

    a, b: (N, 5) arrays of x, y, w, l, yaw. Closed-form separating-axis test on the 4 edge
    normals (shapely would take minutes for millions of trajectories); touching
    boxes do not overlap, as IoU = 0 for them.
    """
    return _overlaps(a, b, (a[:, :2],))[0]


def _overlaps(a: np.ndarray, b: np.ndarray, a_centres: Sequence[np.ndarray]) -> list:
    """`boxes_overlap` of b with box a moved to each (N, 2) centre in `a_centres` (the
    rotation terms and extents are computed once)."""
    ca, sa, cb, sb = np.cos(a[:, 4]), np.sin(a[:, 4]), np.cos(b[:, 4]), np.sin(b[:, 4])
    c = np.abs(ca * cb + sa * sb)  # |cos(yaw_b − yaw_a)|
    s = np.abs(sa * cb - ca * sb)  # |sin(yaw_b − yaw_a)|
    wa, la, wb, lb = a[:, 2] / 2, a[:, 3] / 2, b[:, 2] / 2, b[:, 3] / 2
    reach = (la + lb * c + wb * s, wa + lb * s + wb * c,  # along a's length / width axis
             lb + la * c + wa * s, wb + la * s + wa * c)  # along b's length / width axis
    out = []
    for xy in a_centres:
        dx, dy = b[:, 0] - xy[:, 0], b[:, 1] - xy[:, 1]
        ok = np.abs(dx * ca + dy * sa) < reach[0]
        ok &= np.abs(-dx * sa + dy * ca) < reach[1]
        ok &= np.abs(dx * cb + dy * sb) < reach[2]
        ok &= np.abs(-dx * sb + dy * cb) < reach[3]
        out.append(ok)
    return out


def rects_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rectangles a, b given by their (..., 4, 2) corners (as `bev_corners`) share a
    point → (...) bool. Separating-axis test on the corners, inclusive: rectangles that only
    touch intersect.

    Not `boxes_overlap`: that one is strict (touching boxes do not overlap) and works from
    centres and extents, so the two round differently near contact; the simulated world's
    collision checks (and so its bytes) rely on this one, the motion subclass on that one.
    """
    out = np.ones(a.shape[:-2], bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)[..., :2, :]  # 2 normals per rectangle
        for k in range(2):
            ax = axes[..., k, :][..., None, :]
            pa, pb = (a * ax).sum(-1), (b * ax).sum(-1)
            out &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return out


def subclass_codes(first: np.ndarray, last: np.ndarray, v: np.ndarray, dt_s: np.ndarray
                   ) -> np.ndarray:
    """Motion subclass (docs/metric.md "Motion subclass") of N trajectories as int8 codes
    (index into `pipeline.schemas.SUBCLASSES`). The one implementation of the rule.

    first/last: (N, 5) x, y, w, l, yaw boxes; v: (N, 2) first-box velocity in m/s (NaN → 0);
    dt_s: (N,) seconds between them. IoU(first, last) > 0 → static; else IoU(first shifted
    by v·dt, last) > 0 → linear; else non-linear.
    """
    v = np.nan_to_num(v, nan=0.0)
    shifted = first[:, :2] + v * dt_s[:, None]
    static, linear = _overlaps(first, last, (first[:, :2], shifted))
    out = np.full(first.shape[0], 2, np.int8)
    out[linear] = 1
    out[static] = 0
    return out


def motion_subclass(first: tuple, last: tuple, vx, vy, dt_s) -> np.ndarray:
    """`subclass_codes` as subclass names, for (x, y, w, l, yaw) tuples of (N,) arrays.

    first, last: the step-0 and final-step boxes; vx, vy: (N,) first-box velocity in m/s (NaN
    counts as zero); dt_s: (N,) or scalar seconds between them. Returns an (N,) object array.
    """
    fb = np.stack([np.asarray(c, dtype=np.float64).reshape(-1) for c in first], axis=1)
    lb = np.stack([np.asarray(c, dtype=np.float64).reshape(-1) for c in last], axis=1)
    v = np.stack([np.asarray(vx, dtype=np.float64).reshape(-1),
                  np.asarray(vy, dtype=np.float64).reshape(-1)], axis=1)
    dt = np.broadcast_to(np.asarray(dt_s, dtype=np.float64), fb.shape[:1])
    return np.asarray(SUBCLASSES, dtype=object)[subclass_codes(fb, lb, v, dt)]


def box_velocity(xy: np.ndarray, t_s: np.ndarray, prev: np.ndarray, next_: np.ndarray,
                 max_time_diff_s: float = VELOCITY_MAX_TIME_DIFF_S) -> np.ndarray:
    """nuscenes-devkit `NuScenes.box_velocity` of N annotations at once → (N, 2) m/s.

    xy: (N, 2) centres in m; t_s: (N,) times in s; prev, next_: (N,) row of each annotation's
    prev / next annotation, −1 for none. Central difference over prev and next, one-sided at a
    chain end; NaN without either, or when they lie more than `max_time_diff_s` apart (twice
    that for a central difference).
    """
    n = t_s.shape[0]
    has_p, has_n = prev >= 0, next_ >= 0
    first = np.where(has_p, prev, np.arange(n))
    last = np.where(has_n, next_, np.arange(n))
    dt = t_s[last] - t_s[first]
    max_dt = np.where(has_p & has_n, 2 * max_time_diff_s, max_time_diff_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        vel = (xy[last] - xy[first]) / dt[:, None]
    vel[(~has_p & ~has_n) | (dt > max_dt)] = np.nan
    return vel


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


def invert_rigid(mat: np.ndarray) -> np.ndarray:
    """Inverse of (…, 4, 4) rigid transforms: [R | t]⁻¹ = [Rᵀ | −Rᵀt]."""
    mat = np.asarray(mat, dtype=np.float64)
    out = np.zeros_like(mat)
    rt = np.swapaxes(mat[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, mat[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rigid(rotation: np.ndarray, translation) -> np.ndarray:
    """(N, 3, 3) rotations and (N, 3) translations → (N, 4, 4) homogeneous transforms."""
    rotation = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    out = np.zeros((rotation.shape[0], 4, 4))
    out[:, :3, :3] = rotation
    out[:, :3, 3] = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    out[:, 3, 3] = 1.0
    return out
