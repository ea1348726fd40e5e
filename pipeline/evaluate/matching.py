"""Greedy centre-distance matching (docs/metric.md "Matching") and the reference code's
gated top-K choice, vectorised over all (method, sample) groups at once."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.evaluate.arrays import ranks
from pipeline.evaluate.config import ClassConfig
from pipeline.evaluate.predictions import Hypotheses


def padded(group: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Items with group ids → (n_groups, max) index matrix (−1 padded) and per-item slot."""
    order = np.argsort(group, kind="stable")
    counts = np.bincount(group, minlength=n_groups)
    width = int(counts.max()) if counts.size and counts.max() > 0 else 1
    slot = np.empty(group.size, np.int64)
    slot[order] = ranks(counts)
    pad = np.full((n_groups, width), -1, np.int64)
    pad[group, slot] = np.arange(group.size)
    return pad, slot


def greedy_match(det_group: np.ndarray, det_rank: np.ndarray, det_xy: np.ndarray,
                 gt_pad: np.ndarray, gt_xy: np.ndarray, thresholds: Sequence[float],
                 gate: np.ndarray | None = None) -> np.ndarray:
    """Greedy nearest-centre matching, all groups at once, one round per score rank.

    det_group (D,): row of `gt_pad` holding the candidate GTs of each detection's
    (method, sample, class); det_rank (D,): 0-based rank of the detection in its group by
    matching order; det_xy (D, 2); gt_pad (R, W) GT indices (−1 padded); gt_xy (G, 2).
    Each detection takes the nearest GT not taken by an earlier detection of its group if the
    distance is < threshold (and `gate(d, g)` where given, a (D, W) bool mask).
    Returns (T, D) matched GT index, −1 when unmatched.
    """
    thr = np.asarray(thresholds, np.float64)
    n_t, n_d = thr.size, det_group.size
    out = np.full((n_t, n_d), -1, np.int64)
    if n_d == 0 or gt_xy.shape[0] == 0:
        return out
    pad_valid = gt_pad >= 0
    gxy = gt_xy[np.maximum(gt_pad, 0)]  # (R, W, 2)

    def dists(idx):  # (m, W) distance of detections idx to their group's GTs, inf if none
        rows = det_group[idx]
        diff = gxy[rows] - det_xy[idx, None, :]
        dist = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        dist[~pad_valid[rows]] = np.inf
        if gate is not None:
            dist[~gate[idx]] = np.inf
        return dist

    # A detection with no GT closer than the largest threshold takes nothing and changes
    # nothing for the others: leave it out of the rounds (most false positives). Squared
    # distances with a margin: this may keep a few too many, never too few.
    gx, gy = gxy[..., 0].copy(), gxy[..., 1].copy()
    gx[~pad_valid] = np.inf
    reach2 = (thr.max() * (1 + 1e-6)) ** 2
    chunk = max(1, 2 ** 20 // gt_pad.shape[1])
    near = np.zeros(n_d, bool)
    for lo in range(0, n_d, chunk):
        sl = slice(lo, lo + chunk)
        rows = det_group[sl]
        d2 = (gx[rows] - det_xy[sl, 0, None]) ** 2 + (gy[rows] - det_xy[sl, 1, None]) ** 2
        if gate is not None:
            d2[~gate[sl]] = np.inf
        near[sl] = (d2 < reach2).any(axis=1)
    cand = np.flatnonzero(near)
    if cand.size == 0:
        return out
    # rounds: the r-th remaining detection of every group, in matching order
    cand = cand[np.lexsort((det_rank[cand], det_group[cand]))]
    grp = det_group[cand]
    round_of = ranks(np.diff(np.flatnonzero(np.r_[True, grp[1:] != grp[:-1], True])))
    by_round = np.argsort(round_of, kind="stable")
    bounds = np.searchsorted(round_of[by_round], np.arange(int(round_of.max()) + 2))
    taken = np.zeros((gt_pad.shape[0], n_t, gt_pad.shape[1]), bool)  # (R, T, W)
    for r in range(int(round_of.max()) + 1):
        idx = cand[by_round[bounds[r]:bounds[r + 1]]]
        rows = det_group[idx]
        dist = dists(idx)  # (m, W)
        # all thresholds at once; a group has one detection per rank, so rows are distinct
        dt = np.where(taken[rows], np.inf, dist[:, None, :])  # (m, T, W)
        j = np.argmin(dt, axis=2)  # (m, T)
        ok = np.take_along_axis(dt, j[..., None], axis=2)[..., 0] < thr
        i_ok, t_ok = np.nonzero(ok)
        j_ok = j[i_ok, t_ok]
        out[t_ok, idx[i_ok]] = gt_pad[rows[i_ok], j_ok]
        taken[rows[i_ok], t_ok, j_ok] = True
    return out


def reference_topk(hyps: Hypotheses, cand: np.ndarray, cand_ok: np.ndarray, grp: np.ndarray,
                   rank: np.ndarray, gt_pad: np.ndarray, g_xy: np.ndarray, h: int,
                   cc: ClassConfig) -> np.ndarray:
    """The reference code's K > 1 choice (docs/metric.md "Reference top-K").

    In score order, each detection's rank-0 step-0 box finds the nearest GT not yet claimed
    in its (method, sample); among its top-K hypotheses within the gates (current <
    gate_current, final < gate_final of that GT) the one with the smallest final distance is
    chosen and the GT is claimed; otherwise rank 0. cand, cand_ok: (n, K) hypothesis indices
    and their validity; grp, rank: (n,) as `greedy_match`; g_xy: (G, 7, 2) GT centres.
    Returns (n,) chosen hypothesis index."""
    n = cand.shape[0]
    chosen = cand[:, 0].copy()
    if n == 0 or g_xy.shape[0] == 0:
        return chosen
    taken = np.zeros(gt_pad.shape, bool)
    valid = gt_pad >= 0
    gxy0 = g_xy[np.maximum(gt_pad, 0), 0]  # (R, W, 2)
    by_rank = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[by_rank], np.arange(int(rank.max()) + 2))
    for r in range(int(rank.max()) + 1):
        idx = by_rank[bounds[r]:bounds[r + 1]]
        rows = grp[idx]
        p0 = hyps.xy(0, cand[idx, 0])
        d = np.hypot(gxy0[rows][..., 0] - p0[:, None, 0], gxy0[rows][..., 1] - p0[:, None, 1])
        d[~valid[rows] | taken[rows]] = np.inf
        j = np.argmin(d, axis=1)
        dmin = d[np.arange(idx.size), j]
        has = np.isfinite(dmin)
        g = gt_pad[rows, j]
        gmin = np.maximum(g, 0)
        px, py = hyps.x[cand[idx]], hyps.y[cand[idx]]  # (m, k, h+1)
        cur = np.hypot(px[:, :, 0] - g_xy[gmin, None, 0, 0], py[:, :, 0] - g_xy[gmin, None, 0, 1])
        fin = np.hypot(px[:, :, h] - g_xy[gmin, None, h, 0], py[:, :, h] - g_xy[gmin, None, h, 1])
        fin = np.where(np.isnan(fin), np.inf, fin)
        gate = cand_ok[idx] & (cur < cc.topk_gate_current_m) & (fin < cc.topk_gate_final_m) \
            & has[:, None]
        fin_g = np.where(gate, fin, np.inf)
        b = np.argmin(fin_g, axis=1)
        ok = gate.any(axis=1)
        chosen[idx[ok]] = cand[idx[ok], b[ok]]
        taken[rows[ok], j[ok]] = True
    return chosen
