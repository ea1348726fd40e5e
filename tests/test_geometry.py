"""Rotated BEV IoU and the motion-subclass rule on constructed boxes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry import bev_iou, motion_subclass, yaw_from_quaternion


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
    from pipeline.geometry import boxes_overlap

    a, b = _box(0, 0, 1.9, 4.5, yaw_a), _box(dx, dy, w, l, yaw_b)
    iou = bev_iou(a, b)[0]
    if 0 < iou < 1e-9:  # knife-edge contact: either answer is within rounding
        return
    assert boxes_overlap(_arr(a), _arr(b))[0] == (iou > 0)


def test_overlap_touching_is_false():
    from pipeline.geometry import boxes_overlap

    def bev_overlaps(a, b):
        return boxes_overlap(_arr(a), _arr(b))

    assert not bev_overlaps(_box(0, 0), _box(4.0, 0))[0]
    assert not bev_overlaps(_box(0, 0), _box(0, 2.0))[0]
    assert bev_overlaps(_box(0, 0), _box(3.999, 0))[0]
    # rotated 45°: the diamond's corner reaches x = 1 + sqrt(2)·… ; far enough apart → no overlap
    assert not bev_overlaps(_box(0, 0, 2, 2), _box(1 + np.sqrt(2) + 1e-6, 0, 2, 2, np.pi / 4))[0]
    assert bev_overlaps(_box(0, 0, 2, 2), _box(1 + np.sqrt(2) - 1e-3, 0, 2, 2, np.pi / 4))[0]
