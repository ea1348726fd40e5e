"""BEV corners, rotated IoU, the two overlap tests, the motion-subclass rule and the box
velocity on constructed boxes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry import (
    bev_corners,
    bev_iou,
    box_velocity,
    boxes_overlap,
    motion_subclass,
    rects_intersect,
    subclass_codes,
    yaw_from_quaternion,
)
from pipeline.schemas import SUBCLASSES


def _box(x, y, w=2.0, l=4.0, yaw=0.0):
    return tuple(np.array([v], dtype=float) for v in (x, y, w, l, yaw))


def _arr(box):
    return np.stack(box, axis=1)


def test_iou_hand_values():
    assert bev_iou(_box(0, 0), _box(0, 0))[0] == pytest.approx(1.0)
    # half overlap along the length: inter 2×2=4, union 8+8-4=12
    assert bev_iou(_box(0, 0), _box(2, 0))[0] == pytest.approx(4 / 12)
    # touching edge: zero area overlap
    assert bev_iou(_box(0, 0), _box(4, 0))[0] == 0.0
    # rotated by 90°: 2×2 overlap of a 2×4 and a 4×2 box: inter 4, union 12
    assert bev_iou(_box(0, 0), _box(0, 0, yaw=np.pi / 2))[0] == pytest.approx(4 / 12)


def test_subclass_rule():
    first = _box(0, 0)
    # static: last overlaps first
    assert motion_subclass(first, _box(3.9, 0), [0.0], [0.0], 3.0)[0] == "static"
    # touching (exactly zero overlap) is not static; with zero velocity → non-linear
    assert motion_subclass(first, _box(4.0, 0), [0.0], [0.0], 3.0)[0] == "nonlinear"
    # constant velocity 10 m/s for 3 s lands on the last box → linear
    assert motion_subclass(first, _box(30.0, 0), [10.0], [0.0], 3.0)[0] == "linear"
    # same, but the last box turned 90° and is 3 m off to the side of the CV box → non-linear
    assert motion_subclass(first, _box(30.0, 3.1, yaw=0.0), [10.0], [0.0], 3.0)[0] == "nonlinear"
    # NaN velocity counts as zero
    assert motion_subclass(first, _box(30.0, 0), [np.nan], [np.nan], 3.0)[0] == "nonlinear"
    # rotated last box still overlapping the CV box → linear
    assert motion_subclass(first, _box(30.0, 0, yaw=np.pi / 2), [10.0], [0.0], 3.0)[0] == "linear"


@settings(max_examples=50, deadline=None)
@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(-np.pi, np.pi),
       st.floats(-30, 30), st.floats(-30, 30))
def test_iou_symmetric_and_bounded(x, y, yaw, dx, dy):
    a, b = _box(x, y, yaw=yaw), _box(x + dx, y + dy, 1.5, 3.0, -yaw)
    ab, ba = bev_iou(a, b)[0], bev_iou(b, a)[0]
    assert 0.0 <= ab <= 1.0 + 1e-12
    assert ab == pytest.approx(ba, abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.floats(-np.pi + 1e-6, np.pi - 1e-6))
def test_yaw_from_quaternion_roundtrip(yaw):
    from pyquaternion import Quaternion

    q = Quaternion(axis=[0, 0, 1], angle=yaw)
    assert yaw_from_quaternion(q.w, q.x, q.y, q.z) == pytest.approx(q.yaw_pitch_roll[0], abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.floats(-10, 10), st.floats(-10, 10), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi),
       st.floats(0.3, 5), st.floats(0.3, 8))
def test_separating_axis_overlap_equals_positive_iou(dx, dy, yaw_a, yaw_b, w, l):
    a, b = _box(0, 0, 1.9, 4.5, yaw_a), _box(dx, dy, w, l, yaw_b)
    iou = bev_iou(a, b)[0]
    if 0 < iou < 1e-9:  # knife-edge contact: either answer is within rounding
        return
    assert boxes_overlap(_arr(a), _arr(b))[0] == (iou > 0)


def test_overlap_touching_is_false():
    def bev_overlaps(a, b):
        return boxes_overlap(_arr(a), _arr(b))

    assert not bev_overlaps(_box(0, 0), _box(4.0, 0))[0]
    assert not bev_overlaps(_box(0, 0), _box(0, 2.0))[0]
    assert bev_overlaps(_box(0, 0), _box(3.999, 0))[0]
    # rotated 45°: the diamond's corner reaches x = 1 + sqrt(2)·… ; far enough apart → no overlap
    assert not bev_overlaps(_box(0, 0, 2, 2), _box(1 + np.sqrt(2) + 1e-6, 0, 2, 2, np.pi / 4))[0]
    assert bev_overlaps(_box(0, 0, 2, 2), _box(1 + np.sqrt(2) - 1e-3, 0, 2, 2, np.pi / 4))[0]


def test_bev_corners_hand_values():
    """A 2 × 4 m box at (1, 2) heading +y (yaw 90°): front-left (0, 4), rear-left (0, 0),
    rear-right (2, 0), front-right (2, 4); scalars broadcast against arrays."""
    c = bev_corners(1.0, 2.0, 2.0, 4.0, np.pi / 2)
    assert c.shape == (1, 4, 2)
    np.testing.assert_allclose(c[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
    two = bev_corners(np.array([0.0, 10.0]), 0.0, 2.0, 4.0, 0.0)
    assert two.shape == (2, 4, 2)
    assert two[1].tolist() == [[12.0, 1.0], [8.0, 1.0], [8.0, -1.0], [12.0, -1.0]]


def _unit(x, y, yaw=0.0):
    return bev_corners(x, y, 1.0, 1.0, yaw)


def test_rects_intersect_is_inclusive():
    """Unit squares: half overlap, touching at an edge and touching at a corner intersect;
    1e-9 m apart they do not. A unit square turned 45° (half-diagonal √2/2) beside one at
    the origin reaches its right edge (x = 0.5) from a centre at x = 0.5 + √2/2."""
    origin = _unit(0.0, 0.0)
    assert rects_intersect(origin, _unit(0.5, 0.0)).tolist() == [True]
    assert rects_intersect(origin, _unit(1.0, 0.0)).tolist() == [True]
    assert rects_intersect(origin, _unit(1.0, 1.0)).tolist() == [True]
    assert rects_intersect(origin, _unit(1.0 + 1e-9, 0.0)).tolist() == [False]
    reach = 0.5 + np.sqrt(2) / 2
    assert rects_intersect(origin, _unit(reach - 1e-9, 0.0, np.pi / 4)).tolist() == [True]
    assert rects_intersect(origin, _unit(reach + 1e-9, 0.0, np.pi / 4)).tolist() == [False]
    # element-wise over leading axes
    b = np.concatenate([_unit(0.5, 0.0), _unit(3.0, 0.0)])
    assert rects_intersect(np.repeat(origin, 2, axis=0), b).tolist() == [True, False]


def test_touching_rects_intersect_but_boxes_do_not_overlap():
    """The two tests differ exactly at contact: touching boxes have IoU 0, so `boxes_overlap`
    (motion subclass) says no, while `rects_intersect` (synth collisions) says yes."""
    a, b = _box(0, 0, 1, 1), _box(1.0, 0, 1, 1)
    assert bev_iou(a, b)[0] == 0.0
    assert not boxes_overlap(_arr(a), _arr(b))[0]
    assert rects_intersect(bev_corners(*a), bev_corners(*b))[0]


def test_subclass_names_are_the_codes():
    first = _arr(_box(0, 0))
    last = np.concatenate([_arr(_box(1, 0)), _arr(_box(30, 0)), _arr(_box(30, 10))])
    first = np.repeat(first, 3, axis=0)
    v, dt = np.array([[10.0, 0.0]] * 3), np.full(3, 3.0)
    codes = subclass_codes(first, last, v, dt)
    assert codes.tolist() == [0, 1, 2]
    names = motion_subclass(tuple(first.T), tuple(last.T), v[:, 0], v[:, 1], 3.0)
    assert names.tolist() == [SUBCLASSES[c] for c in codes] == ["static", "linear", "nonlinear"]


def test_box_velocity_hand_values():
    """Chain 0 → 1 → 2 half a second apart: one-sided (1 − 0) / 0.5 = 2 and (3 − 1) / 0.5 = 4,
    central (3 − 0) / 1 = 3 m/s. A lone annotation, and neighbours 2 s apart (> 1.5 s), have
    none (NaN). Chain 5 → 6 → 7 one second apart: central over 2 s (≤ 2 × 1.5) = (4 − 0) / 2."""
    xy = np.array([[0, 0], [1, 0], [3, 0], [7, 7], [0, 0], [4, 0], [0, 0], [0, 1], [0, 4]], float)
    t_s = np.array([0.0, 0.5, 1.0, 5.0, 10.0, 12.0, 20.0, 21.0, 22.0])
    prev = np.array([-1, 0, 1, -1, -1, 4, -1, 6, 7])
    nxt = np.array([1, 2, -1, -1, 5, -1, 7, 8, -1])
    v = box_velocity(xy, t_s, prev, nxt)
    assert v[[0, 1, 2]].tolist() == [[2.0, 0.0], [3.0, 0.0], [4.0, 0.0]]
    assert np.isnan(v[[3, 4, 5]]).all()
    assert v[[6, 7, 8]].tolist() == [[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]]
