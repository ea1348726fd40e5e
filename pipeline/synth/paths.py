"""Paths the agents follow, resampled every DS_M metres.

Vehicles: lane paths along road-centreline routes, with fillet arcs through junctions (radius
`world.TURN_RADIUS_M`, the outer ring's corners `world.CORNER_RADIUS_M`), offset to a lane,
with an optional smooth lane change. Pedestrians: sidewalk loops (corners rounded to 2 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.synth.world import (
    CORNER_RADIUS_M,
    DIRS,
    GRID,
    LANE_OFFSETS_M,
    TURN_RADIUS_M,
    World,
)

DS_M = 0.25  # path resampling step
JUNCTION_ZONE_M = 22.0  # around a junction node
STOP_BEFORE_M = 16.0  # stop line, before the node


@dataclass(frozen=True, eq=False)
class Path:
    """A path resampled every DS_M metres: xy (M, 2) in m, heading (M,) in rad, curvature (M,)
    in 1/m, junction (M,) bool within JUNCTION_ZONE_M of a junction node, stops (K,) arc
    lengths (m) of stop lines; choice the manoeuvre at the first junction ahead (-1 none,
    0 straight, 1 left, 2 right, 3 curve)."""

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
