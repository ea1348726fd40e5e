"""FutureDet backcast association and FaF* integration on hand-built detections."""

from __future__ import annotations

import numpy as np
import pytest

from futuredet.association import associate, backcast_parents, integrate_faf, ranks_within
from futuredet.config import RankMode

DT = 0.5
GATES = np.array([2.0, 1.0])  # car, pedestrian


def box(x, y, bvx=0.0, bvy=0.0):
    return [x, y, 0.0, 2.0, 4.5, 1.6, 0.0, bvx, bvy]


def steps_of(per_step: list[list[list[float]]], scores: list[list[float]], labels=None):
    boxes = [np.array(b, dtype=float).reshape(-1, 9) for b in per_step]
    sc = [np.array(s, dtype=float) for s in scores]
    lab = [np.zeros(len(b), np.int64) for b in boxes] if labels is None else \
        [np.array(v, np.int64) for v in labels]
    return boxes, sc, lab


def two_futures():
    """One car at (0, 0) at step 0; at steps 1–6 two detections: one straight on (+x at 2 m/s)
    and one turning (+y at 2 m/s); each carries the backcast velocity to its own previous
    position."""
    per_step, scores = [[box(0, 0, 2.0, 0.0)]], [[0.9]]
    for s in range(1, 7):
        straight = box(1.0 * s, 0.0, -2.0, 0.0)
        turning = box(0.0, 1.0 * s, 0.0, -2.0)
        per_step.append([straight, turning])
        scores.append([0.8, 0.6 if s < 6 else 0.3])
    return steps_of(per_step, scores)


def test_backcast_parents_hand_case():
    cur = np.array([box(3.0, 0.0, -2.0, 0.0), box(10.0, 0.0, 0.0, 0.0), box(0.0, 0.5)])
    prev = np.array([box(2.1, 0.0), box(0.0, 0.0)])
    # car 0 backcasts to (2, 0): nearest prev 0 at 0.1 m; car 1 is 7.9 m away: gated;
    # the pedestrian at (0, .5) has no pedestrian in prev
    p = backcast_parents(cur, np.array([0, 0, 1]), prev, np.array([0, 0]), DT, GATES)
    assert p.tolist() == [0, -1, -1]
    assert backcast_parents(cur[:0], np.zeros(0, np.int64), prev, np.zeros(2, np.int64), DT,
                            GATES).tolist() == []


def test_two_futures_become_two_hypotheses_of_one_detection():
    boxes, scores, labels = two_futures()
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    assert tr.detection.tolist() == [0, 0] and tr.hypothesis.tolist() == [0, 1]
    assert tr.from_chain.all()
    # rank by the last step's score: the straight future (0.8) before the turn (0.3)
    np.testing.assert_allclose(tr.forecast_score, [0.8, 0.3])
    np.testing.assert_allclose(tr.boxes[0, :, 0], np.arange(7) * 1.0)
    np.testing.assert_allclose(tr.boxes[1, :, 1], np.arange(7) * 1.0)
    # forward velocity = −backcast at s ≥ 1; step 0 keeps the detection's own velocity
    np.testing.assert_allclose(tr.boxes[0, 1:, 7], 2.0)
    np.testing.assert_allclose(tr.boxes[1, 1:, 8], 2.0)
    assert tr.boxes[0, 0, 7] == 2.0 and (tr.detection_score == 0.9).all()


@pytest.mark.parametrize("rank, expect", [
    (RankMode.LAST, [0.8, 0.3]),
    (RankMode.FIRST, [0.9, 0.9]),
    (RankMode.MEAN, [(0.9 + 6 * 0.8) / 7, (0.9 + 5 * 0.6 + 0.3) / 7]),
    (RankMode.PRODUCT, [0.9 * 0.8 ** 6, 0.9 * 0.6 ** 5 * 0.3]),
])
def test_ranking_options(rank, expect):
    boxes, scores, labels = two_futures()
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, rank=rank)
    np.testing.assert_allclose(tr.forecast_score, expect)
    assert tr.hypothesis.tolist() == [0, 1]


def test_max_hypotheses_keeps_the_best():
    boxes, scores, labels = two_futures()
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, max_hypotheses=1)
    assert tr.hypothesis.tolist() == [0] and tr.forecast_score.tolist() == [0.8]


def test_chain_broken_by_gate_is_dropped_and_orphan_keeps_cv():
    boxes, scores, labels = two_futures()
    # the turning detection at step 3 is moved 3 m off: step 4's backcast misses it (gate 2 m)
    boxes[3][1, 0] += 3.0
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    assert tr.detection.tolist() == [0] and tr.from_chain.tolist() == [True]
    # a second current car that nothing reaches gets a constant-velocity future
    boxes[0] = np.vstack([boxes[0], box(30.0, 30.0, 1.0, -1.0)])
    scores[0] = np.array([0.9, 0.5])
    labels[0] = np.array([0, 0])
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    assert tr.detection.tolist() == [0, 1] and tr.from_chain.tolist() == [True, False]
    np.testing.assert_allclose(tr.boxes[1, :, 0], 30.0 + 0.5 * np.arange(7))
    np.testing.assert_allclose(tr.boxes[1, :, 1], 30.0 - 0.5 * np.arange(7))
    assert tr.forecast_score[1] == 0.5


def test_cv_always_adds_a_last_ranked_constant_velocity_hypothesis():
    boxes, scores, labels = two_futures()
    boxes[0] = np.vstack([boxes[0], box(30.0, 30.0, 1.0, -1.0)])
    scores[0] = np.array([0.9, 0.5])
    labels[0] = np.array([0, 0])
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, cv_always=True)
    # detection 0: its two chains, then constant velocity at 2 m/s along x with the lowest
    # chain score (0.3); detection 1 (no chain): the fallback with its detection score
    assert tr.detection.tolist() == [0, 0, 0, 1]
    assert tr.hypothesis.tolist() == [0, 1, 2, 0]
    assert tr.from_chain.tolist() == [True, True, False, False]
    np.testing.assert_allclose(tr.forecast_score, [0.8, 0.3, 0.3, 0.5])
    np.testing.assert_allclose(tr.boxes[2, :, 0], 1.0 * np.arange(7))
    np.testing.assert_allclose(tr.boxes[2, :, 1], 0.0)
    np.testing.assert_allclose(tr.boxes[3, :, 0], 30.0 + 0.5 * np.arange(7))
    # the K = 1 forecast of every detection is the one without the option
    plain = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    top = tr.hypothesis == 0
    np.testing.assert_array_equal(tr.boxes[top], plain.boxes[plain.hypothesis == 0])
    # max_hypotheses counts the constant-velocity one like any other
    tr2 = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, cv_always=True,
                    max_hypotheses=2)
    assert tr2.hypothesis.tolist() == [0, 1, 0] and tr2.from_chain.tolist() == [True, True, False]


def test_cv_first_below_ranks_constant_velocity_first_for_weak_chains():
    boxes, scores, labels = two_futures()  # best chain of detection 0 scores 0.8 at step 6
    weak = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, cv_always=True,
                     cv_first_below=0.9)
    assert weak.from_chain.tolist() == [False, True, True]  # CV first, then the chains
    assert weak.hypothesis.tolist() == [0, 1, 2]
    assert weak.forecast_score[0] == np.nextafter(0.8, np.inf)
    np.testing.assert_allclose(weak.boxes[0, :, 0], 1.0 * np.arange(7))
    strong = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, cv_always=True,
                       cv_first_below=0.8)  # not strictly below: chains stay first
    assert strong.from_chain.tolist() == [True, True, False]


def test_many_to_one_and_classes_do_not_mix():
    # two step-1 pedestrians backcast onto one step-0 pedestrian; a car nearby is ignored
    boxes, scores, labels = steps_of(
        [[box(0, 0), box(0.2, 0)], [box(0.3, 0, -0.4, 0), box(-0.3, 0, 0.4, 0)]],
        [[0.7, 0.9], [0.5, 0.4]], labels=[[1, 0], [1, 1]])
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    assert tr.detection.tolist() == [0, 0, 1]
    assert tr.hypothesis.tolist() == [0, 1, 0] and tr.from_chain.tolist() == [True, True, False]


def test_empty_steps():
    boxes, scores, labels = steps_of([[box(0, 0)]] + [[]] * 6, [[0.5]] + [[]] * 6)
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    assert tr.detection.tolist() == [0] and not tr.from_chain[0]
    boxes, scores, labels = steps_of([[]] * 7, [[]] * 7)
    assert associate(boxes, scores, labels, dt_s=DT, gates_m=GATES).boxes.shape == (0, 7, 9)


def test_ranks_within_groups():
    r = ranks_within(np.array([2, 0, 2, 0, 2]), np.array([0.1, 0.5, 0.9, 0.5, 0.3]))
    assert r.tolist() == [2, 0, 0, 1, 1]


def test_integrate_faf_hand_case():
    b0 = np.array([box(1.0, 2.0)])
    disp = np.array([[[0.5, 0.0], [0.5, 0.5], [0, 0], [0, 0], [0, 0], [1.0, 0.0]]])
    out = integrate_faf(b0, disp, DT)
    np.testing.assert_allclose(out[0, :, 0], [1, 1.5, 2, 2, 2, 2, 3])
    np.testing.assert_allclose(out[0, :, 1], [2, 2, 2.5, 2.5, 2.5, 2.5, 2.5])
    np.testing.assert_allclose(out[0, 1:, 7], [1, 1, 0, 0, 0, 2])


def test_rollouts_are_ranked_after_a_detections_other_hypotheses():
    boxes, scores, labels = two_futures()  # detection 0: chains scored 0.8 and 0.3
    boxes[0] = np.vstack([boxes[0], box(30.0, 30.0, 1.0, -1.0)])
    scores[0] = np.array([0.9, 0.5])
    labels[0] = np.array([0, 0])
    t = np.arange(7.0)
    xy = np.zeros((2, 2, 7, 2))
    xy[0, 0] = np.c_[-t, 0 * t]  # detection 0: backwards along x, then a second path
    xy[0, 1] = np.c_[0 * t, -t]
    xy[1, 0] = np.c_[30 + 2 * t, 30 + 0 * t]  # detection 1: one path only
    logp = np.array([[np.log(0.6), np.log(0.4)], [0.0, -np.inf]])
    tr = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES, rollouts=(xy, logp))
    assert tr.detection.tolist() == [0, 0, 0, 0, 1, 1]
    assert tr.hypothesis.tolist() == [0, 1, 2, 3, 0, 1]
    assert tr.from_chain.tolist() == [True, True, False, False, False, False]
    # lowest other score × path probability: 0.3 · 0.6, 0.3 · 0.4; the fallback's 0.5 · 1.0
    # ties and stays first
    np.testing.assert_allclose(tr.forecast_score, [0.8, 0.3, 0.18, 0.12, 0.5, 0.5])
    np.testing.assert_allclose(tr.boxes[2, :, 0], -t)
    np.testing.assert_allclose(tr.boxes[2, 1:, 7], -1.0 / DT)  # forward velocity, m/s
    np.testing.assert_allclose(tr.boxes[5, :, 0], 30 + 2 * t)
    np.testing.assert_allclose(tr.boxes[4, :, 0], 30.0 + 0.5 * t)  # the fallback, CV
    plain = associate(boxes, scores, labels, dt_s=DT, gates_m=GATES)
    top = tr.hypothesis == 0
    np.testing.assert_array_equal(tr.boxes[top], plain.boxes[plain.hypothesis == 0])
