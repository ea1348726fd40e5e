"""Warp-mode rollouts: FutureDet's own displacement modes followed from each current detection.

With the warped recurrence (`model.warp_modes` M > 0) the network predicts, at every cell and
step i → i+1, M displacement modes and their logits; the features of step i+1 are step i's
splatted along them (see `futuredet.model.StepHeads.warp`). A rollout follows that path from
a current detection's peak cell: each step moves the position by a mode's displacement and
the cell by its rounded displacement (exactly where the model splats the features), and the
next step reads the modes at the new cell. A beam search over the modes of every step keeps
the `beam` most probable paths (product of the step mode probabilities), so a car before a
junction can keep straight-on, left and right where the modes predict them, also when the
branch appears only at a later step.

These are extra hypotheses of the same detection (`decode.mode_beam`), ranked after its
backcast chains and its constant-velocity future: a K = 1 forecast is unchanged.
"""

from __future__ import annotations

import numpy as np


def log_softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    m = x.max(axis=axis, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(axis=axis, keepdims=True))


def mode_beam(flow: np.ndarray, cells: np.ndarray, centres: np.ndarray, beam: int, *,
              unit_m: float, code_to_cells: float, max_code: float) -> tuple[np.ndarray, np.ndarray]:
    """Beam search over one frame's warp modes.

    flow: (S−1, M, 3, H, W) per step i → i+1 the mode displacement codes (dx, dy; code units:
    `unit_m` metres, `code_to_cells` output cells) and mode logits; cells: (N,) flat cell
    index (row · W + column) of each detection's peak; centres: (N, 2) its centre (m).
    Returns xy (N, B, S, 2), the positions of step 0 … S−1 (step 0 = the centre), and logp
    (N, B), the log-probability of each path, best first; B = min(beam, M^(S−1)).
    Vectorised over detections and beams; a path that leaves the grid reads the modes of the
    border cell it left from."""
    s1, m, _, h, w = flow.shape
    n = len(cells)
    row, col = (cells // w)[:, None], (cells % w)[:, None]  # (N, 1) per beam
    pos = centres[:, None, :].astype(np.float64)  # (N, B, 2)
    hist = pos[:, :, None, :]  # (N, B, steps so far, 2)
    logp = np.zeros((n, 1))
    ar = np.arange(n)[:, None]
    for i in range(s1):
        fl = flow[i][:, :, np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)]  # (M, 3, N, B)
        fl = np.moveaxis(fl, (0, 1), (2, 3)).astype(np.float64)  # (N, B, M, 3)
        code = np.clip(fl[..., :2], -max_code, max_code)
        cand = logp[:, :, None] + log_softmax(fl[..., 2])  # (N, B, M)
        b = cand.shape[1]
        new_pos = pos[:, :, None] + code * unit_m  # (N, B, M, 2)
        step = np.rint(code * code_to_cells).astype(np.int64)
        new_row, new_col = row[:, :, None] + step[..., 1], col[:, :, None] + step[..., 0]
        k = min(beam, b * m)
        flat = cand.reshape(n, b * m)
        top = np.argsort(-flat, axis=1, kind="stable")[:, :k]  # (N, k)
        parent = top // m
        logp = np.take_along_axis(flat, top, 1)
        pos = new_pos.reshape(n, b * m, 2)[ar, top]
        row = new_row.reshape(n, b * m)[ar, top]
        col = new_col.reshape(n, b * m)[ar, top]
        hist = np.concatenate([hist[ar, parent], pos[:, :, None]], axis=2)
    return hist, logp
