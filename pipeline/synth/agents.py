"""Agents of one scene: the ego car, parked and moving cars, standing and walking pedestrians.

Vehicles follow lane paths (road centreline routes with fillet arcs through junctions, offset to
a lane, with an optional smooth lane change) under a speed controller with bounded
longitudinal acceleration (+2 / −3.5 m/s²) and a curvature speed limit (lateral acceleration
≤ 2 m/s²), so yaw rate = v·κ stays bounded. Pedestrians walk sidewalk loops (corners rounded
to 2 m) at ≤ 1.6 m/s. Collisions are excluded by construction: candidates are accepted one by
one and rejected when their footprint (inflated 0.3 m) overlaps an accepted agent's at any
10 Hz time step. Agents that never come within the annotation range of the ego are not kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.config import KEYFRAME_EVERY, SWEEP_HZ, MotionParams, SynthConfig
from pipeline.synth.world import (
    CORNER_RADIUS_M,
    DIRS,
    GRID,
    LANE_OFFSETS_M,
    TURN_RADIUS_M,
    World,
    _rect_corners,
)

DS_M = 0.25  # path resampling step
EGO, CAR, PED = 0, 1, 2
A_ACC_CAR, A_BRAKE_CAR, A_LAT_CAR = 2.0, 3.5, 2.0  # m/s²
A_ACC_PED, A_BRAKE_PED, A_LAT_PED = 0.8, 1.2, 1.0
A_PLAN = 1.5  # deceleration the speed-limit profile plans with (< A_BRAKE: margin)
JUNCTION_SPEED_MPS = 5.0
JUNCTION_ZONE_M = 22.0  # around a junction node
STOP_BEFORE_M = 16.0  # stop line, before the node
TAU_S = 0.4  # speed controller time constant
SUBSTEPS = 2  # integration steps per sweep


@dataclass(frozen=True, eq=False)
class Agents:
    """All agents of a scene at the sweep times. Index 0 is the ego vehicle.

    kind (N,) EGO/CAR/PED; parked (N,) bool; size (N, 3) w, l, h in m; x, y, yaw, speed (N, T)
    at the T sweep times; reflect (N,) LiDAR reflectivity; choice (N,) the manoeuvre at the
    first junction ahead (-1 none, 0 straight, 1 left, 2 right, 3 curve).
    """

    kind: np.ndarray
    parked: np.ndarray
    size: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    reflect: np.ndarray
    choice: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)


# --------------------------------------------------------------------------- paths


@dataclass(frozen=True, eq=False)
class Path:
    """A path resampled every DS_M metres: xy (M, 2), heading (M,), curvature (M,) in 1/m,
    vlim (M,) the static speed limit (m/s), stops (K,) arc lengths of stop lines."""

    xy: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    junction: np.ndarray
    stops: np.ndarray
    choice: int


def _arc(p0, centre, r, a0, sweep, step=0.5):
    n = max(int(np.ceil(abs(sweep) * r / step)), 2)
    a = a0 + sweep * np.linspace(0.0, 1.0, n)
    pts = centre + r * np.stack([np.cos(a), np.sin(a)], 1)
    tan = np.sign(sweep) * np.stack([-np.sin(a), np.cos(a)], 1)
    return pts, tan


def _line(p0, p1, step=0.5):
    d = np.hypot(*(p1 - p0))
    n = max(int(np.ceil(d / step)), 1) + 1
    t = (p1 - p0) / max(d, 1e-9)
    return p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0), np.tile(t, (n, 1))


def _route(world: World, i: int, j: int, h: int, d0: float, length: float, p_turn: float,
           rng: np.random.Generator):
    """A random route starting d0 m after node (i, j) heading h → waypoint list of
    (position, radius or 0, junction?) and the first junction's manoeuvre."""
    start = world.node(i, j) + DIRS[h] * d0
    pts = [(start, 0.0, False)]
    total = -d0
    first_choice = -1
    while total < length:
        ni, nj = i + DIRS[h][0], j + DIRS[h][1]
        total += float(np.hypot(*(world.node(ni, nj) - world.node(i, j))))
        opts = world.exits(ni, nj)
        back = (h + 2) % 4
        opts = [o for o in opts if o != back]
        if world.is_corner(ni, nj):
            nh, radius, junction, choice = opts[0], CORNER_RADIUS_M, False, 3
        else:
            turns = [o for o in opts if o != h]
            if h in opts and (not turns or rng.random() >= p_turn):
                nh = h
            else:
                nh = turns[int(rng.integers(len(turns)))]
            radius, junction = (0.0 if nh == h else TURN_RADIUS_M), True
            choice = 0 if nh == h else (1 if nh == (h + 1) % 4 else 2)
        if first_choice < 0:
            first_choice = choice
        pts.append((world.node(ni, nj), radius, junction))
        i, j, h = ni, nj, nh
    # one more straight stretch past the last node
    pts.append((world.node(i, j) + DIRS[h] * 60.0, 0.0, False))
    return pts, first_choice


def _centreline(waypoints):
    """Waypoints with fillet radii → dense centreline (points, unit tangents, junction nodes)."""
    pts, tans = [], []
    cur = np.asarray(waypoints[0][0], dtype=np.float64)
    nodes = []
    for k in range(1, len(waypoints) - 1):
        p, r, junction = waypoints[k]
        if junction:
            nodes.append(p)
        d_in = (p - waypoints[k - 1][0]) / np.hypot(*(p - waypoints[k - 1][0]))
        d_out = (waypoints[k + 1][0] - p) / np.hypot(*(waypoints[k + 1][0] - p))
        if r <= 0.0:
            continue
        t1, t2 = p - r * d_in, p + r * d_out
        left = (d_in[0] * d_out[1] - d_in[1] * d_out[0]) > 0
        n = np.array([-d_in[1], d_in[0]]) if left else np.array([d_in[1], -d_in[0]])
        centre = t1 + r * n
        lp, lt = _line(cur, t1)
        a0 = np.arctan2(*(t1 - centre)[::-1])
        ap, at = _arc(t1, centre, r, a0, np.pi / 2 if left else -np.pi / 2)
        pts += [lp[:-1], ap[:-1]]
        tans += [lt[:-1], at[:-1]]
        cur = t2
    lp, lt = _line(cur, np.asarray(waypoints[-1][0], dtype=np.float64))
    pts.append(lp)
    tans.append(lt)
    return np.concatenate(pts), np.concatenate(tans), np.asarray(nodes).reshape(-1, 2)


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _finish_path(xy: np.ndarray, nodes: np.ndarray, choice: int) -> Path:
    """Resample a dense polyline every DS_M, derive heading, curvature, junction mask, stops."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    xy = xy[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    s = np.arange(0.0, cum[-1], DS_M)
    out = np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], 1)
    d = np.gradient(out, DS_M, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    curvature = np.gradient(heading, DS_M)
    # light smoothing: the curvature jump at a line–arc joint is not resolvable below DS_M
    curvature = np.convolve(curvature, np.ones(5) / 5, mode="same")
    junction = np.zeros(len(s), bool)
    stops = []
    for p in nodes:
        dist = np.hypot(*(out - p).T)
        junction |= dist < JUNCTION_ZONE_M
        near = np.flatnonzero(dist <= STOP_BEFORE_M)
        if len(near) and near[0] > 0:
            stops.append(s[near[0]])
    return Path(out, heading, curvature, junction, np.asarray(stops), choice)


def vehicle_path(world: World, rng: np.random.Generator, *, p_turn: float, lane_change: bool,
                 length: float, near_junction: bool, anchor: np.ndarray | None = None,
                 reach_m: float = np.inf) -> Path:
    """A random lane path of at least `length` m for a vehicle, starting on an edge whose
    start node lies within `reach_m` of some `anchor` point (K, 2)."""
    ii, jj = np.meshgrid(np.arange(GRID), np.arange(GRID), indexing="ij")
    nodes = np.stack([world.xs[ii.ravel()], world.ys[jj.ravel()]], 1)
    ok = np.ones(len(nodes), bool)
    if anchor is not None:
        ok = np.min(np.hypot(*(nodes[:, None] - anchor[None]).transpose(2, 0, 1)), 1) <= reach_m
        if not ok.any():
            ok[:] = True
    allowed = np.flatnonzero(ok)
    while True:
        c = int(allowed[int(rng.integers(len(allowed)))])
        i, j = int(ii.ravel()[c]), int(jj.ravel()[c])
        h = world.exits(i, j)[int(rng.integers(len(world.exits(i, j))))]
        edge = float(np.hypot(*(world.node(i + DIRS[h][0], j + DIRS[h][1]) - world.node(i, j))))
        lo = (CORNER_RADIUS_M if world.is_corner(i, j) else TURN_RADIUS_M) + 2.0
        hi = edge - ((CORNER_RADIUS_M if world.is_corner(i + DIRS[h][0], j + DIRS[h][1])
                      else TURN_RADIUS_M) + 2.0)
        if hi > lo:
            break
    d0 = hi - rng.uniform(0.0, min(45.0, hi - lo)) if near_junction else rng.uniform(lo, hi)
    waypoints, choice = _route(world, i, j, h, d0, length, p_turn, rng)
    centre, tan, nodes = _centreline(waypoints)
    sc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(centre, axis=0).T))])
    lane = int(rng.integers(2))
    offset = np.full(len(centre), LANE_OFFSETS_M[lane])
    if lane_change:
        straight = np.abs(np.diff(np.arctan2(tan[:, 1], tan[:, 0]), append=0.0)) < 1e-9
        span = rng.uniform(35.0, 60.0)
        # starts with a straight run of `span` + 5 m ahead
        bad = np.concatenate([sc[~straight], [np.inf]])
        next_bad = bad[np.searchsorted(bad, sc)]
        starts = np.flatnonzero((sc > 5.0) & (next_bad > sc + span + 5.0)
                                & (sc + span + 5.0 < sc[-1]))[::8]
        if len(starts):
            s0 = sc[starts[int(rng.integers(min(len(starts), 6)))]]
            other = LANE_OFFSETS_M[1 - lane]
            offset = offset + (other - offset[0]) * _smoothstep((sc - s0) / span)
    normal = np.stack([tan[:, 1], -tan[:, 0]], 1)  # right of travel
    return _finish_path(centre + offset[:, None] * normal, nodes, choice)


def walk_path(loop: np.ndarray, rng: np.random.Generator, length: float) -> Path:
    """A pedestrian path along a closed sidewalk loop, either direction, lateral offset ±0.8 m."""
    ring = loop if rng.random() < 0.5 else loop[::-1]
    ring = np.concatenate([ring, ring[:1]])
    seg = np.hypot(*np.diff(ring, axis=0).T)
    start = rng.uniform(0.0, seg.sum())
    reps = int(np.ceil((length + start) / seg.sum())) + 1
    full = np.concatenate([ring[:-1]] * reps + [ring[:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(full, axis=0).T))])
    s = np.arange(start, start + length, 0.25)
    xy = np.stack([np.interp(s, cum, full[:, 0]), np.interp(s, cum, full[:, 1])], 1)
    d = np.gradient(xy, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    xy = xy + rng.uniform(-0.8, 0.8) * np.stack([d[:, 1], -d[:, 0]], 1)
    return _finish_path(xy, np.zeros((0, 2)), -1)


# --------------------------------------------------------------------------- speed control


@dataclass(frozen=True)
class Drive:
    """Longitudinal behaviour of one moving agent (m/s, s, m)."""

    v_cruise: float
    v_after: float  # cruise speed after t_change
    t_change: float
    stop_s: float  # arc length of a stop line (inf: none)
    wait_s: float
    a_acc: float
    a_brake: float
    a_lat: float
    v_start: float


def _speed_limit(path: Path, a_lat: float, junction_speed: float | None) -> np.ndarray:
    v = np.sqrt(a_lat / np.maximum(np.abs(path.curvature), 1e-6))
    if junction_speed is not None:
        v = np.where(path.junction, np.minimum(v, junction_speed), v)
    v = np.minimum(v, 30.0)
    # backward pass: can always brake at A_PLAN to the limit ahead:
    # v²[k] ≤ min_j≥k (v²[j] + 2 A_PLAN DS (j − k))
    c = 2.0 * A_PLAN * DS_M
    j = np.arange(len(v), dtype=np.float64)
    out = np.minimum.accumulate((v * v + c * j)[::-1])[::-1] - c * j
    return np.sqrt(out)


def simulate(paths: list[Path], drives: list[Drive], n_sweeps: int,
             junction_speed: float | None) -> tuple[np.ndarray, ...]:
    """Integrate all agents at SWEEP_HZ × SUBSTEPS → x, y, yaw, speed (N, n_sweeps)."""
    n = len(paths)
    if n == 0:
        z = np.zeros((0, n_sweeps))
        return z, z, z, z
    m = max(len(p.xy) for p in paths)
    vlim = np.zeros((n, m))
    px, py, ph = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m))
    last = np.array([len(p.xy) - 1 for p in paths])
    for k, (p, d) in enumerate(zip(paths, drives)):
        vlim[k, :len(p.xy)] = _speed_limit(p, d.a_lat, junction_speed)
        px[k, :len(p.xy)], py[k, :len(p.xy)], ph[k, :len(p.xy)] = p.xy[:, 0], p.xy[:, 1], p.heading
    g = lambda name: np.array([getattr(d, name) for d in drives])
    v_cruise, v_after, t_change = g("v_cruise"), g("v_after"), g("t_change")
    stop_s, wait_s, a_acc, a_brake = g("stop_s"), g("wait_s"), g("a_acc"), g("a_brake")
    s = np.zeros(n)
    v = np.minimum(g("v_start"), vlim[:, 0])
    waited = np.zeros(n)
    released = ~np.isfinite(stop_s)
    dt = 1.0 / (SWEEP_HZ * SUBSTEPS)
    rows = np.arange(n)
    S, V = np.zeros((n, n_sweeps)), np.zeros((n, n_sweeps))
    V[:, 0] = v
    t = 0.0
    for step in range(1, n_sweeps):
        for _ in range(SUBSTEPS):
            k = np.minimum((s / DS_M).astype(np.int64), last)
            cap = vlim[rows, k]
            to_stop = np.maximum(stop_s - s, 0.0)
            cap = np.where(released, cap, np.minimum(cap, np.sqrt(2.0 * A_PLAN * to_stop)))
            want = np.minimum(np.where(t < t_change, v_cruise, v_after), cap)
            a = np.clip((want - v) / TAU_S, -a_brake, a_acc)
            at_stop = ~released & (to_stop < 1.5) & (v < 0.05)
            waited += np.where(at_stop, dt, 0.0)
            released |= waited >= wait_s
            v_new = np.maximum(v + a * dt, 0.0)
            s = np.minimum(s + 0.5 * (v + v_new) * dt, last * DS_M)
            v = v_new
            t += dt
        S[:, step], V[:, step] = s, v
    k = np.minimum(S / DS_M, (last - 1)[:, None])
    k0 = k.astype(np.int64)
    f = k - k0
    r = rows[:, None]
    xs, ys, yaws = (src[r, k0] * (1 - f) + src[r, k0 + 1] * f for src in (px, py, ph))
    speeds = V
    return xs, ys, yaws, speeds


# --------------------------------------------------------------------------- collisions


def _corners(x, y, yaw, w, l, inflate=0.3):
    return _rect_corners(x, y, l + 2 * inflate, w + 2 * inflate, yaw)


def _sat_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quads a, b (..., 4, 2) → (...) bool overlap."""
    overlap = np.ones(a.shape[:-2], bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)[..., :2, :]  # 2 axes per rectangle
        for k in range(2):
            ax = axes[..., k, :][..., None, :]
            pa, pb = (a * ax).sum(-1), (b * ax).sum(-1)
            overlap &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return overlap


class _Accepted:
    """Footprints of accepted agents at 10 Hz, for collision rejection."""

    def __init__(self, n_steps: int):
        self.idx = np.arange(0, n_steps, 2)
        self.x = np.zeros((0, len(self.idx)))
        self.y = np.zeros((0, len(self.idx)))
        self.yaw = np.zeros((0, len(self.idx)))
        self.wl = np.zeros((0, 2))

    def collides(self, x, y, yaw, w, l) -> bool:
        if len(self.x) == 0:
            return False
        x, y, yaw = (np.broadcast_to(a, (len(self.idx),)) if np.ndim(a) == 0 else a[self.idx]
                     for a in (x, y, yaw))
        r = 0.5 * np.hypot(w, l) + 0.5 * np.hypot(self.wl[:, 0], self.wl[:, 1]) + 0.6
        near = np.hypot(self.x - x, self.y - y) < r[:, None]
        if not near.any():
            return False
        ki, ti = np.nonzero(near)
        a = _corners(x[ti], y[ti], yaw[ti], w, l)
        b = _corners(self.x[ki, ti], self.y[ki, ti], self.yaw[ki, ti], self.wl[ki, 0], self.wl[ki, 1])
        return bool(_sat_overlap(a, b).any())

    def add(self, x, y, yaw, w, l) -> None:
        x, y, yaw = (np.broadcast_to(a, (len(self.idx),)) if np.ndim(a) == 0 else a[self.idx]
                     for a in (x, y, yaw))
        self.x = np.vstack([self.x, x[None]])
        self.y = np.vstack([self.y, y[None]])
        self.yaw = np.vstack([self.yaw, yaw[None]])
        self.wl = np.vstack([self.wl, [[w, l]]])


# --------------------------------------------------------------------------- scene


def _car_size(rng):
    return np.array([rng.uniform(1.75, 2.05), rng.uniform(4.2, 5.1), rng.uniform(1.45, 1.8)])


def _ped_size(rng):
    return np.array([rng.uniform(0.55, 0.75), rng.uniform(0.6, 0.85), rng.uniform(1.55, 1.9)])


def _drive(rng, params: MotionParams, path: Path, duration: float, ego: bool) -> Drive:
    v = rng.uniform(7.0, 10.0) if ego else rng.uniform(6.0, 13.0)
    v_after, t_change = v, np.inf
    if rng.random() < params.p_speed_change:
        v_after = float(np.clip(v + rng.choice([-1, 1]) * rng.uniform(3.0, 6.0), 2.0, 14.0))
        t_change = rng.uniform(0.05, 0.8) * duration
    stop_s, wait = np.inf, 0.0
    if len(path.stops) and rng.random() < params.p_stop:
        stop_s = float(path.stops[0])
        wait = rng.uniform(1.0, 6.0)
    v_start = v if rng.random() > 0.15 else 0.0
    return Drive(v, v_after, t_change, stop_s, wait, A_ACC_CAR, A_BRAKE_CAR, A_LAT_CAR, v_start)


def make_agents(world: World, config: SynthConfig, rng: np.random.Generator) -> Agents:
    """Draw the ego vehicle and the agents around it for one scene."""
    p = config.params
    T = config.n_sweeps
    duration = (T - 1) / SWEEP_HZ
    jspeed = JUNCTION_SPEED_MPS if p.intersection_slowdown else None
    length = 14.0 * duration + 80.0
    kf = np.arange(0, T, KEYFRAME_EVERY)
    R = config.annotation_range_m

    # ego: an interior start so the drive stays inside the map
    _paths, _drives, sizes, kinds, parked, choice = [], [], [], [], [], []
    centre = np.array([[world.xs[1:-1].mean(), world.ys[1:-1].mean()]])
    ego_path = vehicle_path(world, rng, p_turn=min(p.p_turn, 0.4), lane_change=False,
                            length=length, near_junction=False, anchor=centre, reach_m=80.0)
    ego_drive = _drive(rng, p, ego_path, duration, ego=True)
    ex, ey, eyaw, esp = (a[0] for a in simulate([ego_path], [ego_drive], T, jspeed))
    ego_size = np.array([1.95, 4.8, 1.75])
    acc = _Accepted(T)
    acc.add(ex, ey, eyaw, ego_size[0], ego_size[1])
    X, Y, YAW, SP = [ex], [ey], [eyaw], [esp]
    sizes.append(ego_size)
    kinds.append(EGO)
    parked.append(False)
    choice.append(ego_path.choice)

    def useful(x, y):
        return bool((np.hypot(x[kf] - ex[kf], y[kf] - ey[kf]) <= R).any())

    # moving cars: simulate candidates in batches, accept sequentially
    anchor = np.stack([ex[kf], ey[kf]], 1)
    n_moving = 0
    for _batch in range(6):
        if n_moving >= p.moving_cars:
            break
        cand_paths, cand_drives = [], []
        for _ in range(2 * p.moving_cars):
            path = vehicle_path(world, rng, p_turn=p.p_turn,
                                lane_change=rng.random() < p.p_lane_change, length=length,
                                near_junction=rng.random() < p.near_junction,
                                anchor=anchor, reach_m=R + 40.0)
            cand_paths.append(path)
            cand_drives.append(_drive(rng, p, path, duration, ego=False))
        cx, cy, cyaw, csp = simulate(cand_paths, cand_drives, T, jspeed)
        for k in range(len(cand_paths)):
            if n_moving >= p.moving_cars:
                break
            size = _car_size(rng)
            if not useful(cx[k], cy[k]) or acc.collides(cx[k], cy[k], cyaw[k], size[0], size[1]):
                continue
            acc.add(cx[k], cy[k], cyaw[k], size[0], size[1])
            X.append(cx[k]); Y.append(cy[k]); YAW.append(cyaw[k]); SP.append(csp[k])
            sizes.append(size); kinds.append(CAR); parked.append(False)
            choice.append(cand_paths[k].choice)
            n_moving += 1

    # parked cars: slots near the ego's drive
    slots = world.parking_slots
    d_ego = np.min(np.hypot(slots[:, 0, None] - ex[None, kf], slots[:, 1, None] - ey[None, kf]), 1)
    near = np.flatnonzero(d_ego <= R)
    # about two thirds kerbside, the rest from the parking lots, in random order
    kerb, lot = near[world.kerbside[near]], near[~world.kerbside[near]]
    kerb, lot = kerb[rng.permutation(len(kerb))], lot[rng.permutation(len(lot))]
    n_lot = min(len(lot), p.parked_cars // 3)
    order = np.concatenate([lot[:n_lot], kerb, lot[n_lot:]])
    n_parked = 0
    for k in order:
        if n_parked >= p.parked_cars:
            break
        size = _car_size(rng)
        x0, y0 = slots[k, 0] + rng.normal(0, 0.1), slots[k, 1] + rng.normal(0, 0.1)
        yaw0 = slots[k, 2] + rng.normal(0.0, 0.03) + (np.pi if rng.random() < 0.1 else 0.0)
        if acc.collides(x0, y0, yaw0, size[0], size[1]):
            continue
        acc.add(x0, y0, yaw0, size[0], size[1])
        X.append(np.full(T, x0)); Y.append(np.full(T, y0)); YAW.append(np.full(T, yaw0))
        SP.append(np.zeros(T)); sizes.append(size); kinds.append(CAR); parked.append(True)
        choice.append(-1)
        n_parked += 1

    # pedestrians on the sidewalk loops of blocks the ego passes
    loops = [lp for lp in world.sidewalk_loops
             if np.min(np.hypot(lp[:, 0, None] - ex[None, kf], lp[:, 1, None] - ey[None, kf])) <= R]
    if loops:
        n_walk = 0
        cand_paths, cand_drives = [], []
        for _ in range(3 * p.walking_peds):
            cand_paths.append(walk_path(loops[int(rng.integers(len(loops)))], rng,
                                        1.8 * duration + 10.0))
            v = rng.uniform(0.9, 1.6)
            pause = rng.random() < 0.25
            t_pause = rng.uniform(0.1, 0.8) * duration if pause else np.inf
            cand_drives.append(Drive(v, 0.0 if pause else v, t_pause, np.inf, 0.0,
                                     A_ACC_PED, A_BRAKE_PED, A_LAT_PED, v))
        cx, cy, cyaw, csp = simulate(cand_paths, cand_drives, T, None)
        for k in range(len(cand_paths)):
            if n_walk >= p.walking_peds:
                break
            size = _ped_size(rng)
            if not useful(cx[k], cy[k]) or acc.collides(cx[k], cy[k], cyaw[k], size[0], size[1]):
                continue
            acc.add(cx[k], cy[k], cyaw[k], size[0], size[1])
            X.append(cx[k]); Y.append(cy[k]); YAW.append(cyaw[k]); SP.append(csp[k])
            sizes.append(size); kinds.append(PED); parked.append(False); choice.append(-1)
            n_walk += 1
        n_stand = 0
        for _ in range(4 * p.standing_peds):
            if n_stand >= p.standing_peds:
                break
            lp = loops[int(rng.integers(len(loops)))]
            k = int(rng.integers(len(lp)))
            x0, y0 = lp[k] + rng.uniform(-0.8, 0.8, 2)
            yaw0 = rng.uniform(-np.pi, np.pi)
            size = _ped_size(rng)
            if not useful(np.full(T, x0), np.full(T, y0)) or acc.collides(x0, y0, yaw0, size[0], size[1]):
                continue
            acc.add(x0, y0, yaw0, size[0], size[1])
            X.append(np.full(T, x0)); Y.append(np.full(T, y0)); YAW.append(np.full(T, yaw0))
            SP.append(np.zeros(T)); sizes.append(size); kinds.append(PED); parked.append(False)
            choice.append(-1)
            n_stand += 1

    kinds_a = np.asarray(kinds)
    reflect = np.where(kinds_a == PED, rng.uniform(0.15, 0.3, len(kinds)),
                       rng.uniform(0.15, 0.6, len(kinds)))
    yaw_all = np.stack(YAW)
    yaw_all = (yaw_all + np.pi) % (2 * np.pi) - np.pi
    return Agents(kind=kinds_a, parked=np.asarray(parked), size=np.stack(sizes),
                  x=np.stack(X), y=np.stack(Y), yaw=yaw_all, speed=np.stack(SP),
                  reflect=reflect, choice=np.asarray(choice))


def annotated_keyframes(agents: Agents, config: SynthConfig) -> np.ndarray:
    """(N, K) bool: agent n is annotated at keyframe k — from its first to its last keyframe
    within `annotation_range_m` of the ego (contiguous, so the annotation chain has no gaps).
    The ego itself is never annotated."""
    kf = np.arange(0, config.n_sweeps, KEYFRAME_EVERY)
    d = np.hypot(agents.x[:, kf] - agents.x[0, kf], agents.y[:, kf] - agents.y[0, kf])
    inside = d <= config.annotation_range_m
    inside[0] = False
    idx = np.arange(len(kf))
    first = np.where(inside.any(1), np.argmax(inside, 1), len(kf))
    last = np.where(inside.any(1), len(kf) - 1 - np.argmax(inside[:, ::-1], 1), -1)
    return (idx[None] >= first[:, None]) & (idx[None] <= last[:, None])



def keyframe_subclasses(agents: Agents, annotated: np.ndarray, kind: int = CAR) -> np.ndarray:
    """Motion subclass of every complete 3 s window (keyframes t … t+6, all annotated) of the
    agents of `kind`, as `fd prepare` derives it: `pipeline.geometry.motion_subclass` on the
    boxes at t and t+6, velocity by central difference over the neighbouring annotations
    (nuscenes-devkit `box_velocity`). Returns (W,) object array of Subclass values."""
    from pipeline.geometry import motion_subclass
    from pipeline.schemas import HORIZON_STEPS

    kf = np.arange(0, agents.x.shape[1], KEYFRAME_EVERY)
    x, y, yaw = agents.x[:, kf], agents.y[:, kf], agents.yaw[:, kf]
    _n, k = x.shape
    sel = agents.kind == kind
    a, t = np.nonzero(annotated[:, : k - HORIZON_STEPS] & annotated[:, HORIZON_STEPS:] & sel[:, None])
    if len(a) == 0:
        return np.zeros(0, dtype=object)
    has_prev = (t > 0) & annotated[a, np.maximum(t - 1, 0)]
    has_next = annotated[a, np.minimum(t + 1, k - 1)] & (t + 1 < k)
    t0 = np.where(has_prev, t - 1, t)
    t1 = np.where(has_next, t + 1, t)
    dt = (t1 - t0) * 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        vx = np.where(dt > 0, (x[a, t1] - x[a, t0]) / dt, np.nan)
        vy = np.where(dt > 0, (y[a, t1] - y[a, t0]) / dt, np.nan)
    w, l = agents.size[a, 0], agents.size[a, 1]
    last = t + HORIZON_STEPS
    return motion_subclass((x[a, t], y[a, t], w, l, yaw[a, t]),
                           (x[a, last], y[a, last], w, l, yaw[a, last]), vx, vy, HORIZON_STEPS * 0.5)
