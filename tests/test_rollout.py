"""Warp-mode rollouts (beam search over FutureDet's displacement modes) on a hand-built flow."""

from __future__ import annotations

import numpy as np
import pytest

from futuredet.config import Method, apply_overrides, make_config
from futuredet.rollout import mode_beam
from pipeline.errors import FdInputError


def hand_flow() -> np.ndarray:
    """Two steps, two modes, a 5 × 5 grid, one code unit = one metre = one cell. From cell
    (row 2, column 1): mode 0 moves +x (p 0.7), mode 1 +y (p 0.3). At the cell mode 0 reaches,
    (2, 2): +x with p 0.9 or −y with p 0.1; at the cell mode 1 reaches, (3, 1): +y or +x, 0.5
    each."""
    flow = np.zeros((2, 2, 3, 5, 5), np.float32)
    flow[0, 0, :, 2, 1] = (1, 0, np.log(0.7))
    flow[0, 1, :, 2, 1] = (0, 1, np.log(0.3))
    flow[1, 0, :, 2, 2] = (1, 0, np.log(0.9))
    flow[1, 1, :, 2, 2] = (0, -1, np.log(0.1))
    flow[1, 0, :, 3, 1] = (0, 1, np.log(0.5))
    flow[1, 1, :, 3, 1] = (1, 0, np.log(0.5))
    return flow


def test_beam_keeps_the_most_probable_paths_with_their_probabilities():
    xy, logp = mode_beam(hand_flow(), np.array([2 * 5 + 1]), np.array([[1.5, 2.5]]), 3,
                         unit_m=1.0, code_to_cells=1.0, max_code=4.0)
    assert xy.shape == (1, 3, 3, 2) and logp.shape == (1, 3)
    np.testing.assert_allclose(np.exp(logp[0]), [0.63, 0.15, 0.15], rtol=1e-6)
    np.testing.assert_allclose(xy[0, 0], [[1.5, 2.5], [2.5, 2.5], [3.5, 2.5]])
    np.testing.assert_allclose(xy[0, 1], [[1.5, 2.5], [1.5, 3.5], [1.5, 4.5]])
    np.testing.assert_allclose(xy[0, 2], [[1.5, 2.5], [1.5, 3.5], [2.5, 3.5]])
    # a beam of 4 adds the unlikely branch; 2 modes over 2 steps allow no more than 4 paths
    xy4, logp4 = mode_beam(hand_flow(), np.array([11]), np.array([[1.5, 2.5]]), 9,
                           unit_m=1.0, code_to_cells=1.0, max_code=4.0)
    assert logp4.shape == (1, 4)
    np.testing.assert_allclose(np.exp(logp4[0, 3]), 0.07, rtol=1e-6)
    np.testing.assert_allclose(xy4[0, 3, 2], [2.5, 1.5])


def test_metres_cells_and_the_clamp_are_separate_scales():
    flow = np.zeros((1, 1, 3, 4, 8), np.float32)
    flow[0, 0, :2] = np.array([6.0, 0.0])[:, None, None]  # clamped to 4 code units
    xy, logp = mode_beam(flow, np.array([0, 9]), np.array([[0.0, 0.0], [5.0, 5.0]]), 2,
                         unit_m=2.5, code_to_cells=0.5, max_code=4.0)
    assert xy.shape == (2, 1, 2, 2)
    np.testing.assert_allclose(xy[:, 0, 1], [[10.0, 0.0], [15.0, 5.0]])
    np.testing.assert_allclose(logp, 0.0)


def test_negative_beam_is_rejected():
    assert make_config(Method.FUTUREDET).decode.mode_beam == 5
    with pytest.raises(FdInputError, match="decode.mode_beam must be ≥ 0"):
        apply_overrides(make_config(Method.FUTUREDET), ["decode.mode_beam=-1"])
