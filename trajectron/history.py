"""Agent states for the Trajectron++-style forecaster, from ground truth or from tracks.

A *node* is one object at one keyframe (a ground-truth step-0 box, or a tracked detection);
`Nodes.prev` links it to the same object at the previous keyframe. An *agent* is a node to be
forecast. Shapes (N agents, H = `HISTORY_STEPS` = 8 keyframes = 4 s at 2 Hz, T =
`HORIZON_STEPS` = 6, S = 5 state values (x, y, vx, vy, heading), m, m/s, rad):

- `Agents.hist` (N, H, S) float32: the agent's states, oldest → newest, the current keyframe at
  index H − 1, in the agent's frame at the current keyframe (origin at its centre, x along its
  heading), so `hist[:, -1]` = (0, 0, v_forward, v_left, 0). Steps before the history's start
  are 0 and `hist_mask` (N, H) bool is False there (always True at H − 1).
- `Agents.neigh` (N, H, 2, 6) float32: per history keyframe and per neighbour class (0 car,
  1 pedestrian), the sum over the other nodes of that keyframe within the edge type's radius
  (car–car 30 m, car–pedestrian 20 m, pedestrian–pedestrian 10 m) of their state relative to
  the agent's state at that keyframe (Δx, Δy, Δvx, Δvy in the agent's current frame, Δheading
  wrapped to (−π, π]), and their count; 0 where `hist_mask` is False.
- `Agents.fut` (N, T, S) float32: the future steps 1 … T in the same frame (ground truth only;
  zeros for tracks), `fut_mask` (N, T) bool.
- `Agents.cls` (N,) int64 class code (`CLASSES` order); `origin` (N, 3) float64 global x, y
  (m) and heading (rad) of the current box: agent frame → global is p_g = origin_xy + R(heading)
  p; `node` (N,) int64 the agent's node row.

Velocities: a NULL (NaN) velocity is the backward finite difference of positions over the real
time to the previous node of the object; 0 where there is none. Everything is vectorised:
histories follow `prev` H − 1 times over all agents at once; neighbour sums come from one
sparse pairing of the nodes of each sample (processed in chunks of `PAIR_CHUNK` pairs).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.errors import FdInputError
from pipeline.schemas import HORIZON_STEPS, ObjectClass

HISTORY_STEPS = 8
STATE_DIM = 5
NEIGH_DIM = 6
CLASSES = tuple(c.value for c in ObjectClass)  # class codes: 0 car, 1 pedestrian
PAIR_CHUNK = 4_000_000


@dataclasses.dataclass(frozen=True)
class Nodes:
    """M objects at keyframes (see the module doc). Arrays (M,)."""

    sample: np.ndarray  # int64 keyframe (sample) index; neighbours share it
    t_s: np.ndarray  # float64 keyframe time, s
    cls: np.ndarray  # int64 class code
    x: np.ndarray  # float64 global centre, m
    y: np.ndarray
    yaw: np.ndarray  # float64 heading, rad
    vx: np.ndarray  # float64 global velocity, m/s; NaN = unknown
    vy: np.ndarray
    prev: np.ndarray  # int64 node of the same object at the previous keyframe, −1: none


@dataclasses.dataclass(frozen=True)
class Agents:
    hist: np.ndarray
    hist_mask: np.ndarray
    neigh: np.ndarray
    fut: np.ndarray
    fut_mask: np.ndarray
    cls: np.ndarray
    origin: np.ndarray
    node: np.ndarray

    def __len__(self) -> int:
        return int(self.cls.size)

    def take(self, idx: np.ndarray) -> Agents:
        return Agents(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))


@dataclasses.dataclass(frozen=True)
class Radii:
    """Edge-type radii, m (Trajectron++'s nuScenes values)."""

    car_car_m: float = 30.0
    car_pedestrian_m: float = 20.0
    pedestrian_pedestrian_m: float = 10.0

    def matrix(self) -> np.ndarray:
        """(2, 2) radius by (agent class, neighbour class) code."""
        return np.array([[self.car_car_m, self.car_pedestrian_m],
                         [self.car_pedestrian_m, self.pedestrian_pedestrian_m]])


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to (−π, π]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def filled_velocity(nodes: Nodes) -> tuple[np.ndarray, np.ndarray]:
    """(vx, vy) (M,) with NaN replaced by the backward finite difference to `prev`, else 0."""
    vx, vy = nodes.vx.astype(np.float64), nodes.vy.astype(np.float64)
    bad = ~(np.isfinite(vx) & np.isfinite(vy))
    p = np.maximum(nodes.prev, 0)
    dt = nodes.t_s - nodes.t_s[p]
    ok = bad & (nodes.prev >= 0) & (dt > 0)
    safe = np.where(ok, dt, 1.0)
    fx = np.where(ok, (nodes.x - nodes.x[p]) / safe, 0.0)
    fy = np.where(ok, (nodes.y - nodes.y[p]) / safe, 0.0)
    return np.where(bad, fx, vx), np.where(bad, fy, vy)


def neighbour_sums(nodes: Nodes, vx: np.ndarray, vy: np.ndarray, radii: Radii = Radii()
                   ) -> np.ndarray:
    """(M, 2, 6) per node and neighbour class: Σ over the other nodes of the same sample within
    the edge type's radius (distance ≤ radius) of (Δx, Δy, Δvx, Δvy) in GLOBAL axes, Δheading
    (wrapped), 1. One sparse pairing: every node with every node of its sample, in chunks."""
    m = nodes.sample.size
    out = np.zeros((m, 2, NEIGH_DIM))
    if m == 0:
        return out
    rad = radii.matrix()
    order = np.argsort(nodes.sample, kind="stable")
    _, start, count = np.unique(nodes.sample[order], return_index=True, return_counts=True)
    group = np.repeat(np.arange(start.size), count)  # group of each sorted node
    n_pairs = count[group]  # pairs of each sorted node
    cum = np.concatenate([[0], np.cumsum(n_pairs)])
    bounds = np.unique(np.concatenate([np.searchsorted(cum, np.arange(0, cum[-1], PAIR_CHUNK),
                                                       side="right") - 1, [m]]))
    flat = np.zeros((2 * m, NEIGH_DIM))
    for lo, hi in itertools.pairwise(bounds):
        a_sorted = np.repeat(np.arange(lo, hi), n_pairs[lo:hi])
        within = np.arange(a_sorted.size) - np.repeat(cum[lo:hi] - cum[lo], n_pairs[lo:hi])
        b_sorted = start[group[a_sorted]] + within
        a, b = order[a_sorted], order[b_sorted]
        dx, dy = nodes.x[b] - nodes.x[a], nodes.y[b] - nodes.y[a]
        keep = (a != b) & (np.hypot(dx, dy) <= rad[nodes.cls[a], nodes.cls[b]])
        a, b, dx, dy = a[keep], b[keep], dx[keep], dy[keep]
        feats = (dx, dy, vx[b] - vx[a], vy[b] - vy[a], wrap(nodes.yaw[b] - nodes.yaw[a]),
                 np.ones(a.size))
        slot = a * 2 + nodes.cls[b]
        for j, f in enumerate(feats):
            flat[:, j] += np.bincount(slot, weights=f, minlength=2 * m)
    return flat.reshape(m, 2, NEIGH_DIM) + out


def _to_frame(ox, oy, oh, x, y, vx, vy, yaw):
    """Global (x, y, vx, vy, yaw) → the frame at origin (ox, oy) with heading oh (broadcast)."""
    c, s = np.cos(oh), np.sin(oh)
    dx, dy = x - ox, y - oy
    return (c * dx + s * dy, -s * dx + c * dy, c * vx + s * vy, -s * vx + c * vy, wrap(yaw - oh))


def build_agents(nodes: Nodes, agents: np.ndarray, *, history: int = HISTORY_STEPS,
                 radii: Radii = Radii(), future: dict | None = None) -> Agents:
    """Agent arrays (module doc) for node rows `agents` (N,).

    future: optional ground truth, a dict of (N, T) float64 arrays x, y, vx, vy (NaN = unknown:
    finite difference to the previous step), yaw and a (N, T) bool `mask`, global."""
    agents = np.asarray(agents, np.int64)
    n = agents.size
    vx, vy = filled_velocity(nodes)
    rows = np.full((n, history), -1, np.int64)
    rows[:, -1] = agents
    cur = agents
    for k in range(1, history):
        cur = np.where(cur >= 0, nodes.prev[np.maximum(cur, 0)], -1)
        rows[:, history - 1 - k] = cur
    mask = rows >= 0
    r = np.maximum(rows, 0)
    ox, oy, oh = (a[agents][:, None] for a in (nodes.x, nodes.y, nodes.yaw))
    st = np.stack(_to_frame(ox, oy, oh, nodes.x[r], nodes.y[r], vx[r], vy[r], nodes.yaw[r]), -1)
    hist = np.where(mask[..., None], st, 0.0)
    sums = neighbour_sums(nodes, vx, vy, radii)[r]  # (N, H, 2, 6) global axes
    c, s = np.cos(oh)[..., None], np.sin(oh)[..., None]
    neigh = sums.copy()
    for i, j in ((0, 1), (2, 3)):  # rotate Δposition and Δvelocity into the agent frame
        neigh[..., i] = c * sums[..., i] + s * sums[..., j]
        neigh[..., j] = -s * sums[..., i] + c * sums[..., j]
    neigh = np.where(mask[..., None, None], neigh, 0.0)
    fut = np.zeros((n, HORIZON_STEPS, STATE_DIM))
    fut_mask = np.zeros((n, HORIZON_STEPS), bool)
    if future is not None:
        fx, fy, fyaw, fm = future["x"], future["y"], future["yaw"], future["mask"]
        px = np.concatenate([nodes.x[agents][:, None], fx], 1)
        py = np.concatenate([nodes.y[agents][:, None], fy], 1)
        dvx, dvy = np.diff(px, axis=1) / 0.5, np.diff(py, axis=1) / 0.5
        fvx = np.where(np.isfinite(future["vx"]), future["vx"], dvx)
        fvy = np.where(np.isfinite(future["vy"]), future["vy"], dvy)
        fs = np.stack(_to_frame(ox, oy, oh, fx, fy, fvx, fvy, fyaw), -1)
        fut = np.where(fm[..., None] & np.isfinite(fs), fs, 0.0)
        fut_mask = fm.copy()
    return Agents(hist=hist.astype(np.float32), hist_mask=mask, neigh=neigh.astype(np.float32),
                  fut=fut.astype(np.float32), fut_mask=fut_mask, cls=nodes.cls[agents].copy(),
                  origin=np.stack([nodes.x[agents], nodes.y[agents], nodes.yaw[agents]], 1),
                  node=agents)


def _codes(values: list) -> np.ndarray:
    return np.unique(np.asarray(values, object).astype(str), return_inverse=True)[1].astype(
        np.int64)


def _class_codes(col) -> np.ndarray:
    names = np.asarray(col, object).astype(str)
    bad = ~np.isin(names, CLASSES)
    if bad.any():
        raise FdInputError(f"unknown class {names[bad][0]!r} (known: {', '.join(CLASSES)})")
    code = np.zeros(names.size, np.int64)
    for i, c in enumerate(CLASSES):
        code[names == c] = i
    return code


def _num(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)


def _sample_index(samples: pa.Table, tokens) -> np.ndarray:
    pos = pc.index_in(tokens, value_set=samples.column("sample_token").combine_chunks())
    if pos.null_count:
        bad = pc.filter(tokens, pc.is_null(pos)).unique()
        raise FdInputError(f"{len(bad)} sample token(s) not in the samples table, e.g. "
                           f"{bad[0].as_py()}")
    return pos.to_numpy(zero_copy_only=False).astype(np.int64)


def gt_agents(samples: pa.Table, gt_tracks: pa.Table, gt_boxes: pa.Table, split: str, *,
              drop_parked: bool = False, radii: Radii = Radii(),
              history: int = HISTORY_STEPS, past_velocity: bool = True) -> Agents:
    """Training agents of `split`: every (sample, instance) with a complete future
    (gt_tracks.subclass not NULL); nodes = the step-0 boxes of the split's samples, linked to
    the same instance at the scene's previous keyframe (samples.frame_idx − 1; a missing
    keyframe ends the history). drop_parked: leave out cars whose motion subclass is static
    (the original's parked-vehicle filter; fd has no attributes, `static` stands in).
    past_velocity: every history state's velocity is the backward difference of positions to
    the previous node (0 at an object's first node), so no input sees past the current
    keyframe (Trajectron++ after its fix of issues #26 / #40); False: the devkit's box
    velocity, a central difference that looks 0.5 s ahead (fd's runs before config
    version 3)."""
    samples = samples.filter(pc.equal(samples.column("split"), split))
    if samples.num_rows == 0:
        raise FdInputError(f"split {split!r} has no samples in the workspace")
    tokens = samples.column("sample_token").combine_chunks()
    keep = pc.is_in(gt_tracks.column("sample_token"), value_set=tokens)
    tr = gt_tracks.filter(keep).select(["sample_token", "instance_token", "class", "subclass"])
    b0 = gt_boxes.filter(pc.equal(gt_boxes.column("step"), 0))
    b0 = b0.filter(pc.is_in(b0.column("sample_token"), value_set=tokens))
    nodes_t = tr.join(b0, ["sample_token", "instance_token"], join_type="inner")
    sidx = _sample_index(samples, nodes_t.column("sample_token"))
    scene = _codes(samples.column("scene_name").to_pylist())[sidx]
    frame = samples.column("frame_idx").to_numpy().astype(np.int64)[sidx]
    ts = samples.column("timestamp_us").to_numpy().astype(np.int64)[sidx] / 1e6
    inst = _codes(nodes_t.column("instance_token").to_pylist())
    span = int(frame.max(initial=0)) + 2
    key = (scene * (int(inst.max(initial=0)) + 1) + inst) * span + frame
    order = np.argsort(key)
    prev_key = key - 1
    pos = np.searchsorted(key[order], prev_key)
    pos = np.minimum(pos, key.size - 1)
    found = key[order][pos] == prev_key if key.size else np.zeros(0, bool)
    prev = np.where(found, order[pos], -1)
    nodes = Nodes(sample=sidx, t_s=ts, cls=_class_codes(nodes_t.column("class").to_pylist()),
                  x=_num(nodes_t, "x_m"), y=_num(nodes_t, "y_m"), yaw=_num(nodes_t, "yaw_rad"),
                  vx=np.full(nodes_t.num_rows, np.nan) if past_velocity
                  else _num(nodes_t, "vx_mps"),
                  vy=np.full(nodes_t.num_rows, np.nan) if past_velocity
                  else _num(nodes_t, "vy_mps"), prev=prev)
    sub = np.asarray(nodes_t.column("subclass").to_pylist(), object)
    is_agent = np.array([v is not None for v in sub], bool)
    if drop_parked:
        is_agent &= ~((nodes.cls == CLASSES.index("car")) & (sub == "static"))
    agents = np.nonzero(is_agent)[0]
    # future steps 1 … T of the agents, by (sample, instance)
    fb = gt_boxes.filter(pc.greater(gt_boxes.column("step"), 0))
    fb = fb.filter(pc.is_in(fb.column("sample_token"), value_set=tokens))
    ak = np.char.add(np.char.add(np.asarray(nodes_t.column("sample_token").to_pylist(), str)[agents],
                                 "|"), np.asarray(nodes_t.column("instance_token").to_pylist(),
                                                  str)[agents])
    fk = np.char.add(np.char.add(np.asarray(fb.column("sample_token").to_pylist(), str), "|"),
                     np.asarray(fb.column("instance_token").to_pylist(), str))
    a_order = np.argsort(ak)
    p = np.minimum(np.searchsorted(ak[a_order], fk), max(ak.size - 1, 0))
    hit = (ak[a_order][p] == fk) if ak.size else np.zeros(fk.size, bool)
    step = fb.column("step").to_numpy().astype(np.int64)
    hit &= step <= HORIZON_STEPS
    ai, si = a_order[p[hit]], step[hit] - 1
    fut = {k: np.full((agents.size, HORIZON_STEPS), np.nan) for k in ("x", "y", "vx", "vy", "yaw")}
    for k, col in (("x", "x_m"), ("y", "y_m"), ("vx", "vx_mps"), ("vy", "vy_mps"),
                   ("yaw", "yaw_rad")):
        fut[k][ai, si] = _num(fb, col)[hit]
    fut["mask"] = np.isfinite(fut["x"])
    return build_agents(nodes, agents, history=history, radii=radii, future=fut)


def track_agents(samples: pa.Table, tracks: pa.Table, *, radii: Radii = Radii(),
                 history: int = HISTORY_STEPS) -> Agents:
    """Agents for every row of a TRACKS table (`baselines.tracking.TRACKS`), in row order: the
    history is the track's previous rows (track_index − 1, − 2, …), ended where a row follows
    coasted keyframes (gap_frames > 0: the history's steps are 0.5 s apart); velocities as
    detected (NULL: finite differences, else 0); neighbours: the other rows of the sample."""
    sidx = _sample_index(samples, tracks.column("sample_token"))
    ts = samples.column("timestamp_us").to_numpy().astype(np.int64)[sidx] / 1e6
    tid = tracks.column("track_id").to_numpy().astype(np.int64)
    tix = tracks.column("track_index").to_numpy().astype(np.int64)
    gap = tracks.column("gap_frames").to_numpy().astype(np.int64)
    span = int(tix.max(initial=0)) + 2
    key = (tid - int(tid.min(initial=0))) * span + tix
    order = np.argsort(key)
    prev_key = key - 1
    pos = np.minimum(np.searchsorted(key[order], prev_key), max(key.size - 1, 0))
    found = (key[order][pos] == prev_key) & (gap == 0) & (tix > 0) if key.size else \
        np.zeros(0, bool)
    prev = np.where(found, order[pos] if key.size else 0, -1)
    nodes = Nodes(sample=sidx, t_s=ts, cls=_class_codes(tracks.column("class").to_pylist()),
                  x=_num(tracks, "x_m"), y=_num(tracks, "y_m"), yaw=_num(tracks, "yaw_rad"),
                  vx=_num(tracks, "vx_mps"), vy=_num(tracks, "vy_mps"), prev=prev)
    return build_agents(nodes, np.arange(tracks.num_rows), history=history, radii=radii)
