"""Agents of one scene: the ego car, parked and moving cars, standing and walking pedestrians.

Moving cars follow lane paths (`paths.vehicle_path`) under the speed controller of
`kinematics`; parked cars take kerbside and parking-lot slots near the ego's drive; pedestrians
walk sidewalk loops at 0.9–1.6 m/s (a quarter pause once) or stand on them. Collisions are
excluded by construction: candidates are accepted one by one and rejected when they collide
with an accepted agent (`collisions.Footprints`). Moving agents and standing pedestrians that
never come within the annotation range of the ego at a keyframe are not kept.

Candidates are drawn from the scene's generator lazily, one when one more is needed, so the
random stream (and with it the dataset's bytes) follows from the acceptance order alone.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from pipeline.synth.collisions import Footprints
from pipeline.synth.config import KEYFRAME_EVERY, SWEEP_HZ, MotionParams, SynthConfig
from pipeline.synth.kinematics import (
    A_ACC_CAR,
    A_ACC_PED,
    A_BRAKE_CAR,
    A_BRAKE_PED,
    A_LAT_CAR,
    A_LAT_PED,
    JUNCTION_SPEED_MPS,
    Drive,
    simulate,
)
from pipeline.synth.paths import Path, vehicle_path, walk_path
from pipeline.synth.world import World

EGO, CAR, PED = 0, 1, 2
EGO_SIZE_M = (1.95, 4.8, 1.75)  # w, l, h
MOVING_CAR_BATCHES = 6  # of 2 × moving_cars candidates each, at most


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


@dataclass(frozen=True, eq=False)
class _Candidate:
    """One drawn agent: size (3,) w, l, h in m; x, y, yaw, speed (T,) at the sweep times;
    useful: it may be kept (moving agents and standing pedestrians: it comes within the
    annotation range of the ego at some keyframe)."""

    kind: int
    parked: bool
    size: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    choice: int
    useful: bool = True


@dataclass(frozen=True, eq=False)
class _Scene:
    """What the candidate draws of one scene share (m, s, m/s)."""

    world: World
    params: MotionParams
    n_sweeps: int
    duration_s: float
    path_length_m: float
    junction_speed: float | None  # every car's limit through a junction (None: curvature only)
    range_m: float  # annotation range
    keyframes: np.ndarray  # (K,) sweep index of each keyframe
    ego: _Candidate

    def near_ego(self, x: np.ndarray, y: np.ndarray) -> bool:
        """Whether x, y (T,) come within the annotation range of the ego at some keyframe."""
        kf, ego = self.keyframes, self.ego
        return bool((np.hypot(x[kf] - ego.x[kf], y[kf] - ego.y[kf]) <= self.range_m).any())

    def still(self, kind: int, parked: bool, size: np.ndarray, x0: float, y0: float,
              yaw0: float) -> _Candidate:
        """A candidate standing at x0, y0 (m) with heading yaw0 (rad) the whole scene."""
        t = self.n_sweeps
        return _Candidate(kind, parked, size, np.full(t, x0), np.full(t, y0), np.full(t, yaw0),
                          np.zeros(t), -1)


class _Roster:
    """The agents accepted so far, in order, and their footprints."""

    def __init__(self, n_sweeps: int):
        self.footprints = Footprints(n_sweeps)
        self.agents: list[_Candidate] = []

    def add(self, c: _Candidate) -> None:
        self.footprints.add(c.x, c.y, c.yaw, c.size[0], c.size[1])
        self.agents.append(c)

    def fill(self, candidates: Iterator[_Candidate], quota: int) -> None:
        """Accept candidates in order, skipping useless and colliding ones, until `quota` are
        accepted or the candidates run out; the next candidate is drawn only while short."""
        accepted = 0
        while accepted < quota:
            c = next(candidates, None)
            if c is None:
                return
            if c.useful and not self.footprints.collides(c.x, c.y, c.yaw, c.size[0], c.size[1]):
                self.add(c)
                accepted += 1


def make_agents(world: World, config: SynthConfig, rng: np.random.Generator) -> Agents:
    """Draw the ego vehicle and the agents around it for one scene."""
    p = config.params
    n_sweeps = config.n_sweeps
    duration = (n_sweeps - 1) / SWEEP_HZ
    jspeed = JUNCTION_SPEED_MPS if p.intersection_slowdown else None
    length = 14.0 * duration + 80.0
    ego = _ego(world, p, rng, n_sweeps, duration, length, jspeed)
    scene = _Scene(world, p, n_sweeps, duration, length, jspeed, config.annotation_range_m,
                   np.arange(0, n_sweeps, KEYFRAME_EVERY), ego)
    roster = _Roster(n_sweeps)
    roster.add(ego)
    roster.fill(_moving_cars(scene, rng), p.moving_cars)
    roster.fill(_parked_cars(scene, _parking_order(scene, rng), rng), p.parked_cars)
    # pedestrians on the sidewalk loops of blocks the ego passes
    kf = scene.keyframes
    loops = [lp for lp in world.sidewalk_loops
             if np.min(np.hypot(lp[:, 0, None] - ego.x[None, kf],
                                lp[:, 1, None] - ego.y[None, kf])) <= scene.range_m]
    if loops:
        roster.fill(_walking_peds(scene, loops, rng), p.walking_peds)
        roster.fill(_standing_peds(scene, loops, rng), p.standing_peds)
    return _assemble(roster.agents, rng)


def _car_size(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(1.75, 2.05), rng.uniform(4.2, 5.1), rng.uniform(1.45, 1.8)])


def _ped_size(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(0.55, 0.75), rng.uniform(0.6, 0.85), rng.uniform(1.55, 1.9)])


def _drive(rng: np.random.Generator, params: MotionParams, path: Path, duration: float,
           ego: bool) -> Drive:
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


def _ego(world: World, p: MotionParams, rng: np.random.Generator, n_sweeps: int,
         duration: float, length: float, jspeed: float | None) -> _Candidate:
    """The ego vehicle: an interior start so that the drive stays inside the map."""
    centre = np.array([[world.xs[1:-1].mean(), world.ys[1:-1].mean()]])
    path = vehicle_path(world, rng, p_turn=min(p.p_turn, 0.4), lane_change=False,
                        length=length, near_junction=False, anchor=centre, reach_m=80.0)
    drive = _drive(rng, p, path, duration, ego=True)
    x, y, yaw, speed = (a[0] for a in simulate([path], [drive], n_sweeps, jspeed))
    return _Candidate(EGO, False, np.array(EGO_SIZE_M), x, y, yaw, speed, path.choice)


def _moving_cars(scene: _Scene, rng: np.random.Generator) -> Iterator[_Candidate]:
    """Cars on lane paths starting near the ego's drive, simulated in batches."""
    p, kf = scene.params, scene.keyframes
    anchor = np.stack([scene.ego.x[kf], scene.ego.y[kf]], 1)
    for _batch in range(MOVING_CAR_BATCHES):
        paths, drives = [], []
        for _ in range(2 * p.moving_cars):
            path = vehicle_path(scene.world, rng, p_turn=p.p_turn,
                                lane_change=rng.random() < p.p_lane_change,
                                length=scene.path_length_m,
                                near_junction=rng.random() < p.near_junction,
                                anchor=anchor, reach_m=scene.range_m + 40.0)
            paths.append(path)
            drives.append(_drive(rng, p, path, scene.duration_s, ego=False))
        x, y, yaw, speed = simulate(paths, drives, scene.n_sweeps, scene.junction_speed)
        for k in range(len(paths)):
            yield _Candidate(CAR, False, _car_size(rng), x[k], y[k], yaw[k], speed[k],
                             paths[k].choice, scene.near_ego(x[k], y[k]))


def _parking_order(scene: _Scene, rng: np.random.Generator) -> np.ndarray:
    """Slots within the annotation range of the ego's keyframe positions, in the order they
    are tried: about a third of the quota from the parking lots, then kerbside, then the rest
    of the lots, each group in random order."""
    slots, kf = scene.world.parking_slots, scene.keyframes
    d_ego = np.min(np.hypot(slots[:, 0, None] - scene.ego.x[None, kf],
                            slots[:, 1, None] - scene.ego.y[None, kf]), 1)
    near = np.flatnonzero(d_ego <= scene.range_m)
    kerb, lot = near[scene.world.kerbside[near]], near[~scene.world.kerbside[near]]
    kerb, lot = kerb[rng.permutation(len(kerb))], lot[rng.permutation(len(lot))]
    n_lot = min(len(lot), scene.params.parked_cars // 3)
    return np.concatenate([lot[:n_lot], kerb, lot[n_lot:]])


def _parked_cars(scene: _Scene, order: np.ndarray, rng: np.random.Generator
                 ) -> Iterator[_Candidate]:
    """Cars standing in the slots `order`, jittered; one in ten faces the other way."""
    slots = scene.world.parking_slots
    for k in order:
        size = _car_size(rng)
        x0, y0 = slots[k, 0] + rng.normal(0, 0.1), slots[k, 1] + rng.normal(0, 0.1)
        yaw0 = slots[k, 2] + rng.normal(0.0, 0.03) + (np.pi if rng.random() < 0.1 else 0.0)
        yield scene.still(CAR, True, size, x0, y0, yaw0)


def _walking_peds(scene: _Scene, loops: list[np.ndarray], rng: np.random.Generator
                  ) -> Iterator[_Candidate]:
    """Pedestrians walking a sidewalk loop (3 × the quota, simulated at once)."""
    paths, drives = [], []
    for _ in range(3 * scene.params.walking_peds):
        paths.append(walk_path(loops[int(rng.integers(len(loops)))], rng,
                               1.8 * scene.duration_s + 10.0))
        v = rng.uniform(0.9, 1.6)
        pause = rng.random() < 0.25
        t_pause = rng.uniform(0.1, 0.8) * scene.duration_s if pause else np.inf
        drives.append(Drive(v, 0.0 if pause else v, t_pause, np.inf, 0.0,
                            A_ACC_PED, A_BRAKE_PED, A_LAT_PED, v))
    x, y, yaw, speed = simulate(paths, drives, scene.n_sweeps, None)
    for k in range(len(paths)):
        yield _Candidate(PED, False, _ped_size(rng), x[k], y[k], yaw[k], speed[k], -1,
                         scene.near_ego(x[k], y[k]))


def _standing_peds(scene: _Scene, loops: list[np.ndarray], rng: np.random.Generator
                   ) -> Iterator[_Candidate]:
    """Pedestrians standing on a sidewalk loop, any heading (4 × the quota at most)."""
    for _ in range(4 * scene.params.standing_peds):
        lp = loops[int(rng.integers(len(loops)))]
        k = int(rng.integers(len(lp)))
        x0, y0 = lp[k] + rng.uniform(-0.8, 0.8, 2)
        yaw0 = rng.uniform(-np.pi, np.pi)
        size = _ped_size(rng)
        c = scene.still(PED, False, size, x0, y0, yaw0)
        yield dataclasses.replace(c, useful=scene.near_ego(c.x, c.y))


def _assemble(rows: list[_Candidate], rng: np.random.Generator) -> Agents:
    """Accepted candidates (the ego first) → Agents, drawing each one's reflectivity."""
    kind = np.asarray([c.kind for c in rows])
    reflect = np.where(kind == PED, rng.uniform(0.15, 0.3, len(kind)),
                       rng.uniform(0.15, 0.6, len(kind)))
    yaw = np.stack([c.yaw for c in rows])
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    return Agents(kind=kind, parked=np.asarray([c.parked for c in rows]),
                  size=np.stack([c.size for c in rows]), x=np.stack([c.x for c in rows]),
                  y=np.stack([c.y for c in rows]), yaw=yaw,
                  speed=np.stack([c.speed for c in rows]), reflect=reflect,
                  choice=np.asarray([c.choice for c in rows]))
