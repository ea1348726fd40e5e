"""The tracks table and the table-level pieces both tracker rules and the oracle share: the
TRACKS schema, the run summary, CenterPoint's greedy assignment, a track's sequence columns, and
tracks read back as detections (`baselines.tracking` re-exports them)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.schemas import DETECTIONS, conform

# A detection's row (the DETECTIONS columns, so a tracks table is self-contained) + its track.
TRACKS = pa.schema(list(DETECTIONS) + [
    ("track_id", pa.int64()),  # unique within the table; tracks never span scenes
    ("track_index", pa.int32()),  # 0 for a track's first detection, then 1, 2, …
    ("age_frames", pa.int32()),  # keyframes since the track's first detection
    ("gap_frames", pa.int16()),  # keyframes coasted since the track's previous detection
])


@dataclasses.dataclass(frozen=True)
class TrackSummary:
    detections: int  # rows tracked
    tracks: int
    scenes: int
    breaks: int  # keyframes of a scene the detections do not cover (every track ends there)


def greedy_assign(dist: np.ndarray) -> np.ndarray:
    """(N, M) distances, rows in priority order, inf where not allowed → (N,) int64 column
    each row takes (−1: none). Row i takes its nearest column still free (CenterPoint's
    greedy_assignment)."""
    dist = np.array(dist, dtype=np.float64)
    out = np.full(dist.shape[0], -1, np.int64)
    if dist.shape[1] == 0:
        return out
    for i in range(dist.shape[0]):
        j = int(dist[i].argmin())
        if np.isfinite(dist[i, j]):
            out[i] = j
            dist[:, j] = np.inf
    return out


def frames(samples: pa.Table, tokens: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """(scene code (N,), frame_idx (N,)) of each token's sample."""
    pos = pc.index_in(tokens, value_set=samples.column("sample_token")).to_numpy()
    scene = pc.dictionary_encode(samples.column("scene_name")).combine_chunks().indices
    return scene.to_numpy()[pos].astype(np.int64), samples.column("frame_idx").to_numpy()[pos]


def sequence_columns(key: np.ndarray, scene: np.ndarray, frame: np.ndarray
                      ) -> tuple[np.ndarray, ...]:
    """Rows grouped by `key` (int64, one track each), ordered by (scene, frame) →
    (track_id numbered by first appearance, track_index, age_frames, gap_frames), all (N,)."""
    n = key.size
    order = np.lexsort((frame, scene, key))
    k, f = key[order], frame[order]
    first = np.r_[True, k[1:] != k[:-1]] if n else np.zeros(0, bool)
    start = np.maximum.accumulate(np.where(first, np.arange(n), 0)) if n else first
    index, age, gap = (np.zeros(n, np.int64) for _ in range(3))
    index[order] = np.arange(n) - start
    age[order] = f - f[start]
    gap[order] = np.where(first, 0, f - np.r_[f[:1], f[:-1]] - 1)
    # number the tracks by their first detection's (scene, frame, key)
    heads = order[first]
    rank = np.empty(heads.size, np.int64)
    rank[np.lexsort((key[heads], frame[heads], scene[heads]))] = np.arange(heads.size)
    tid = np.empty(n, np.int64)
    tid[order] = np.repeat(rank, np.diff(np.r_[np.nonzero(first)[0], n]))
    return tid, index, age, gap


def tracks_as_detections(tracks: pa.Table, samples: pa.Table) -> pa.Table:
    """A TRACKS table → DETECTIONS whose velocity is the track's own: (position − the track's
    previous position) / their real time apart, for every row after a track's first; a first
    row keeps the detected velocity. Method = the tracks' method."""
    t = conform(tracks, TRACKS, "tracks")
    scene, frame = frames(samples, t.column("sample_token"))
    pos = pc.index_in(t.column("sample_token"), value_set=samples.column("sample_token")).to_numpy()
    ts = samples.column("timestamp_us").to_numpy()[pos]
    tid = t.column("track_id").to_numpy()
    order = np.lexsort((frame, scene, tid))
    x, y = t.column("x_m").to_numpy()[order], t.column("y_m").to_numpy()[order]
    tt = ts[order] / 1e6
    same = np.r_[False, tid[order][1:] == tid[order][:-1]]
    dt = np.where(same, tt - np.r_[tt[:1], tt[:-1]], 1.0)
    vx = np.where(same, (x - np.r_[x[:1], x[:-1]]) / dt, t.column("vx_mps").to_numpy()[order])
    vy = np.where(same, (y - np.r_[y[:1], y[:-1]]) / dt, t.column("vy_mps").to_numpy()[order])
    vxs, vys = np.empty_like(vx), np.empty_like(vy)
    vxs[order], vys[order] = vx, vy
    det = t.select(DETECTIONS.names)
    det = det.set_column(det.schema.get_field_index("vx_mps"), "vx_mps", pa.array(vxs))
    return det.set_column(det.schema.get_field_index("vy_mps"), "vy_mps", pa.array(vys))
