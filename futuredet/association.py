"""FutureDet backcast association (paper §4): per-step detections → ranked trajectories.

Every step-6 detection is cast back with its backcast velocity to step 5 and matched to the
nearest step-5 detection of its class within a gate; that one is cast back to step 4, and so
on down to step 0. Matching is many-to-one, so several futures can hang off one current
detection. A chain broken by the gate is dropped. Current detections that no chain reaches
keep a constant-velocity future (with `cv_always`, every detection gets one, ranked after its
chains: a K = 1 forecast is unchanged, a top-K set gains the constant-velocity future that
chains on moving cars often miss). With the warped recurrence, warp-mode rollouts
(`futuredet.rollout`) can be appended as further hypotheses, ranked last. Vectorised per step
(a distance matrix per step pair).

Arrays per step s: boxes (N_s, 9) (x, y, z, w, l, h, yaw, vx, vy; at s ≥ 1 the velocity slot
holds the backcast velocity: (centre at s−1 − centre at s) / dt), scores (N_s,), labels (N_s,).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from futuredet.config import RankMode


@dataclass(frozen=True)
class Trajectories:
    """Hypotheses of one frame: T trajectories over S steps.

    detection: (T,) index of the step-0 detection each belongs to (the detection_id within
    the frame); hypothesis: (T,) rank within its detection (0 = best); boxes: (T, S, 9) with
    forward velocities (m/s) at every step; detection_score, forecast_score: (T,)."""

    detection: np.ndarray
    hypothesis: np.ndarray
    boxes: np.ndarray
    detection_score: np.ndarray
    forecast_score: np.ndarray
    from_chain: np.ndarray  # (T,) bool: False for a constant-velocity hypothesis


def backcast_parents(cur: np.ndarray, cur_labels: np.ndarray, prev: np.ndarray,
                     prev_labels: np.ndarray, dt_s: float, gates_m: np.ndarray) -> np.ndarray:
    """For each detection at step s (cur (N, 9), velocity slot = backcast velocity), the index
    of the nearest step s−1 detection of its class (prev (M, 9)) to its backcast position,
    or −1 when none lies within the class gate (gates_m[label], metres, strictly below)."""
    if len(cur) == 0:
        return np.zeros(0, np.int64)
    if len(prev) == 0:
        return np.full(len(cur), -1, np.int64)
    back = cur[:, 0:2] + cur[:, 7:9] * dt_s
    d = np.linalg.norm(back[:, None, :] - prev[None, :, 0:2], axis=-1)  # (N, M)
    d = np.where(cur_labels[:, None] == prev_labels[None, :], d, np.inf)
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(cur)), j] < gates_m[cur_labels]
    return np.where(ok, j, -1)


def rank_scores(chain_scores: np.ndarray, rank: RankMode) -> np.ndarray:
    """(T, S) per-step detection scores of chains → (T,) forecast scores."""
    if rank is RankMode.LAST:
        return chain_scores[:, -1]
    if rank is RankMode.FIRST:
        return chain_scores[:, 0]
    if rank is RankMode.MEAN:
        return chain_scores.mean(1)
    return chain_scores.prod(1)


def ranks_within(groups: np.ndarray, score: np.ndarray) -> np.ndarray:
    """0-based rank of each item within its group by descending score (ties: input order)."""
    order = np.lexsort((np.arange(len(score)), -score, groups))
    g = groups[order]
    start = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1]
    first = np.repeat(start, np.diff(np.r_[start, len(g)]))
    ranks = np.empty(len(score), np.int64)
    ranks[order] = np.arange(len(g)) - first
    return ranks


def associate(boxes: list[np.ndarray], scores: list[np.ndarray], labels: list[np.ndarray], *,
              dt_s: float, gates_m: np.ndarray, rank: RankMode = RankMode.LAST,
              max_hypotheses: int = 0, cv_always: bool = False,
              cv_first_below: float = 0.0,
              rollouts: tuple[np.ndarray, np.ndarray] | None = None) -> Trajectories:
    """Backcast association of one frame's per-step detections (see the module doc).

    gates_m: (C,) gate per class index. max_hypotheses: keep at most this many per current
    detection (0 = all). cv_always: a constant-velocity hypothesis for every current
    detection, scored with its detection's lowest chain score and ranked after its chains
    (a detection without chains: its detection score, as the fallback). cv_first_below (with
    cv_always): where a detection's best chain scores below this, its constant-velocity
    hypothesis is ranked first instead (scored just above that chain). rollouts: (xy
    (N0, B, S, 2), logp (N0, B)) warp-mode paths of the current detections
    (`futuredet.rollout.mode_beam`; −inf logp = none): each becomes a hypothesis ranked after
    the detection's others, scored with their lowest score × its path probability. Returns
    every current detection with ≥ 1 hypothesis."""
    s_n = len(boxes)
    n0 = len(boxes[0])
    parents = [backcast_parents(boxes[s], labels[s], boxes[s - 1], labels[s - 1], dt_s, gates_m)
               for s in range(1, s_n)]  # parents[s-1]: step s → step s−1
    # chains from the last step down to step 0, vectorised over chains
    idx = np.zeros((len(boxes[-1]), s_n), np.int64)
    idx[:, -1] = np.arange(len(boxes[-1]))
    alive = np.ones(len(boxes[-1]), bool)
    for s in range(s_n - 1, 0, -1):
        if not alive.any() or len(parents[s - 1]) == 0:
            alive[:] = False
            break
        p = parents[s - 1][np.where(alive, idx[:, s], 0)]
        alive &= p >= 0
        idx[:, s - 1] = np.where(alive, p, 0)
    idx = idx[alive]
    chain_boxes = np.stack([boxes[s][idx[:, s]] for s in range(s_n)], 1) if len(idx) else \
        np.zeros((0, s_n, 9))
    chain_scores = np.stack([scores[s][idx[:, s]] for s in range(s_n)], 1) if len(idx) else \
        np.zeros((0, s_n))
    # forward velocities: step 0 keeps its regressed velocity; step s ≥ 1 is −backcast
    if len(idx):
        chain_boxes[:, 1:, 7:9] = -chain_boxes[:, 1:, 7:9]
    det = idx[:, 0]
    f_score = rank_scores(chain_scores, rank)
    # constant-velocity future for current detections no chain reaches (or all of them)
    orphan = np.arange(n0) if cv_always else np.setdiff1d(np.arange(n0), det)
    cv_score = scores[0][orphan].astype(np.float64)
    if cv_always and len(det):
        lowest = np.full(n0, np.inf)
        np.minimum.at(lowest, det, f_score)
        best = np.full(n0, -np.inf)
        np.maximum.at(best, det, f_score)
        chained = np.isfinite(lowest)
        first = chained & (best < cv_first_below)
        cv_score = np.where(first, np.nextafter(best, np.inf),
                            np.where(chained, lowest, cv_score))
    b0 = boxes[0][orphan]
    t = dt_s * np.arange(s_n)
    cv = np.repeat(b0[:, None, :], s_n, axis=1)
    cv[:, :, 0:2] = b0[:, None, 0:2] + np.nan_to_num(b0[:, None, 7:9]) * t[None, :, None]
    all_boxes = np.concatenate([chain_boxes, cv])
    all_det = np.concatenate([det, orphan])
    all_f = np.concatenate([f_score, cv_score])
    from_chain = np.r_[np.ones(len(det), bool), np.zeros(len(orphan), bool)]
    if rollouts is not None and len(all_det):
        r_boxes, r_det, r_score = _rollout_hypotheses(boxes[0], rollouts, all_det, all_f, dt_s)
        all_boxes = np.concatenate([all_boxes, r_boxes])
        all_det = np.concatenate([all_det, r_det])
        all_f = np.concatenate([all_f, r_score])
        from_chain = np.r_[from_chain, np.zeros(len(r_det), bool)]
    if len(all_det):
        # the current box of every hypothesis is its detection's own box
        all_boxes[:, 0] = boxes[0][all_det]
    hyp = ranks_within(all_det, all_f) if len(all_det) else np.zeros(0, np.int64)
    keep = hyp < max_hypotheses if max_hypotheses > 0 else np.ones(len(hyp), bool)
    order = np.lexsort((hyp[keep], all_det[keep]))
    sel = np.flatnonzero(keep)[order]
    return Trajectories(detection=all_det[sel], hypothesis=hyp[sel], boxes=all_boxes[sel],
                        detection_score=scores[0][all_det[sel]], forecast_score=all_f[sel],
                        from_chain=from_chain[sel])


def _rollout_hypotheses(boxes0: np.ndarray, rollouts: tuple[np.ndarray, np.ndarray],
                        det: np.ndarray, f_score: np.ndarray, dt_s: float):
    """Rollout paths → (boxes (R, S, 9), detection (R,), score (R,)): the current box carried
    along each path (forward velocity = step displacement / dt), scored with its detection's
    lowest other hypothesis score × the path probability."""
    xy, logp = rollouts
    n0 = logp.shape[0]
    lowest = np.full(n0, np.inf)
    np.minimum.at(lowest, det, f_score)
    ok = np.isfinite(logp) & np.isfinite(lowest)[:, None]
    r_det, r_beam = np.nonzero(ok)
    path = xy[r_det, r_beam]  # (R, S, 2)
    out = np.repeat(boxes0[r_det][:, None, :], path.shape[1], axis=1)
    out[:, :, 0:2] = path
    out[:, 1:, 7:9] = np.diff(path, axis=1) / dt_s
    return out, r_det, lowest[r_det] * np.exp(logp[r_det, r_beam])


def integrate_faf(boxes0: np.ndarray, displacements: np.ndarray, dt_s: float) -> np.ndarray:
    """FaF*: current boxes (N, 9) and per-step centre displacements (N, H, 2) (step k−1 → k,
    metres) → (N, H+1, 9) trajectories; velocity at step k ≥ 1 = displacement_k / dt."""
    h = displacements.shape[1]
    out = np.repeat(boxes0[:, None, :], h + 1, axis=1)
    out[:, 1:, 0:2] = boxes0[:, None, 0:2] + np.cumsum(displacements, axis=1)
    out[:, 1:, 7:9] = displacements / dt_s
    return out
