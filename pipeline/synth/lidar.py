"""A spinning LiDAR ray-cast with open3d's `RaycastingScene` against the ground, buildings,
poles, vehicles and pedestrians: occlusion, range noise, range-dependent dropouts, intensity.

Each sweep is cast at one instant (the sweep timestamp): the ego and agents' motion during
the 50 ms revolution is ignored (no rolling-shutter skew). The ego body is not in the scene
(like a mast-mounted sensor, it neither returns nor occludes); returns closer than
`min_range_m` are dropped.

Speed (benchmarks/synth.py): the static scene (ground, buildings, poles) is built once per
scene and every ray is cast against it; the agents get a small scene per sweep, cast only with
the rays of the beam × azimuth cells that can reach an agent's bounding cylinder
(`SceneCaster.agent_rays`, conservative: the other rays cannot hit an agent, so the result is
the same as casting all of them); each ray keeps the nearer of its two hits.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pipeline.synth.agents import EGO, PED, Agents
from pipeline.synth.config import LidarParams
from pipeline.synth.world import GRASS, ROAD, SIDEWALK, UNIT_BOX, World, box_mesh, static_mesh

GROUND_REFLECT = {GRASS: 0.12, ROAD: 0.07, SIDEWALK: 0.2}
BUILDING_REFLECT, POLE_REFLECT = 0.35, 0.5
CAR_TRIS, PED_TRIS = 24, 12
# slack of the agent-ray pre-filter: metres added to the bounding cylinder (covers float32
# rounding of the rays' origin) and radians added to its angular extent (float32 directions)
_PAD_M, _PAD_RAD = 0.05, 1e-4


class Lidar:
    """Ray directions of one revolution in the sensor frame (x right, y forward, z up, as
    nuScenes' LIDAR_TOP): dirs (N, 3) unit float64, ring (N,) beam index (0 = lowest).
    Ray b · azimuth_steps + j has elevation elevation[b] (rad, increasing) and azimuth
    j · 2π / azimuth_steps (rad, from sensor x towards sensor y)."""

    def __init__(self, params: LidarParams):
        self.params = params
        el = np.deg2rad(np.linspace(params.elevation_min_deg, params.elevation_max_deg, params.beams))
        az = np.linspace(0.0, 2 * np.pi, params.azimuth_steps, endpoint=False)
        E, A = np.meshgrid(el, az, indexing="ij")
        self.dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        self.dirs32 = self.dirs.astype(np.float32)
        self.ring = np.repeat(np.arange(params.beams, dtype=np.float32), params.azimuth_steps)
        self.elevation = el

    def cells(self, cx: np.ndarray, cy: np.ndarray, radius: np.ndarray, top: np.ndarray,
              origin: np.ndarray, yaw: float) -> np.ndarray:
        """(beams, azimuth_steps) bool: the rays (of a sensor at `origin` (3,) turned by `yaw`
        (rad) about z) that can meet one of the K vertical cylinders (centre cx, cy (K,), radius
        (K,), z from 0 to top (K,); metres, global frame). Conservative: a ray's cell is set
        when its beam's elevation and its azimuth fall within a cylinder's angular extent,
        widened by `_PAD_RAD` for float32 directions."""
        B, S = self.params.beams, self.params.azimuth_steps
        cover = np.zeros((B, 3 * S), bool)  # azimuth unrolled over [-2π, 4π)
        if len(cx) == 0:
            return cover[:, :S]
        dx, dy = cx - origin[0], cy - origin[1]
        rho = np.hypot(dx, dy)
        far = rho > radius + 0.1  # else the sensor is (nearly) inside: every ray
        r_in = np.where(far, rho - radius, 1.0)  # nearest horizontal distance
        half = np.arcsin(np.minimum(radius / np.maximum(rho, 1e-9), 1.0)) + _PAD_RAD
        centre = np.mod(np.arctan2(dy, dx) - yaw, 2 * np.pi)  # azimuth in the sensor frame
        rel_top, rel_bottom = top - origin[2], -_PAD_M - origin[2]
        el_hi = np.where(rel_top >= 0, np.arctan2(rel_top, r_in), np.arctan2(rel_top, rho + radius))
        el_lo = np.arctan2(rel_bottom, r_in)
        b0 = np.where(far, np.searchsorted(self.elevation, el_lo - _PAD_RAD, side="left"), 0)
        b1 = np.where(far, np.searchsorted(self.elevation, el_hi + _PAD_RAD, side="right"), B)
        step = 2 * np.pi / S
        j0 = np.where(far, np.floor((centre - half) / step), 0).astype(np.int64) + S
        j1 = np.where(far, np.ceil((centre + half) / step) + 1, S).astype(np.int64) + S
        # a slice per cylinder (≤ a few hundred) is much cheaper than a 2-D difference array
        for lo, hi, a0, a1 in zip(b0.tolist(), b1.tolist(), j0.tolist(), j1.tolist()):
            cover[lo:hi, a0:min(a1, a0 + S)] = True
        return cover[:, :S] | cover[:, S:2 * S] | cover[:, 2 * S:]


class SceneCaster:
    """Casts sweeps of one scene: the static mesh is converted once, agents every sweep."""

    def __init__(self, world: World, agents: Agents, lidar: Lidar, nthreads: int = 0):
        self.world, self.agents, self.lidar, self.nthreads = world, agents, lidar, nthreads
        v, f, kind = static_mesh(world)
        # the static scene is built (and its BVH committed) once; agents get a small scene per
        # sweep, and each ray takes the nearer of the two hits
        self._static = o3d.t.geometry.RaycastingScene()
        self._static.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        self._face_ground = kind == 0
        self._face_rho = np.where(kind == 1, BUILDING_REFLECT, POLE_REFLECT).astype(np.float32)
        self._ground_lut = np.array([GROUND_REFLECT[GRASS], GROUND_REFLECT[ROAD],
                                     GROUND_REFLECT[SIDEWALK]], np.float32)
        self._scene = None
        self._face_agent = np.zeros(0, np.int64)
        # local vertices (N, 8, 3) of each agent's boxes as box_mesh builds them: car body from
        # z = 0.05 to 0.6 h, cabin (shifted back by 0.05 l) from 0.6 h to h, pedestrian 80 % of
        # its footprint from 0 to h
        w, l, h = agents.size[:, 0], agents.size[:, 1], agents.size[:, 2]
        self._body = UNIT_BOX[None] * np.stack([l, w, 0.6 * h - 0.05], 1)[:, None]
        self._cabin = UNIT_BOX[None] * np.stack([0.55 * l, 0.92 * w, 0.4 * h], 1)[:, None]
        self._cabin_z0 = 0.6 * h
        self._ped = UNIT_BOX[None] * np.stack([0.8 * l, 0.8 * w, h], 1)[:, None]
        self._faces = box_mesh(np.zeros(2 * len(agents)), 0, 0, 1, 1, 1, 0)[1].astype(np.uint32)
        # agent geometry lies within a vertical cylinder of this radius around (x, y), z ∈ [0, h]
        self._radius = 0.5 * np.hypot(agents.size[:, 0], agents.size[:, 1]) + _PAD_M

    def _build(self, t: int, near: np.ndarray) -> None:
        """RaycastingScene of the agents `near` at sweep t (None when there are none): a car is
        a body box and a cabin box, a pedestrian one box (`box_mesh` layout: boxes of all car
        bodies, then all cabins, then pedestrians; box k owns faces 12k … 12k + 11)."""
        a = self.agents
        cars = near[a.kind[near] != PED]
        peds = near[a.kind[near] == PED]
        x, y, yaw = a.x[:, t], a.y[:, t], a.yaw[:, t]
        cc, sc = np.cos(yaw[cars]), np.sin(yaw[cars])
        back = -0.05 * a.size[cars, 1]
        # the same float64 arithmetic as box_mesh, with the boxes' local vertices precomputed
        bx = np.concatenate([x[cars], x[cars] + back * cc, x[peds]])[:, None]
        by = np.concatenate([y[cars], y[cars] + back * sc, y[peds]])[:, None]
        c = np.concatenate([cc, cc, np.cos(yaw[peds])])[:, None]
        s = np.concatenate([sc, sc, np.sin(yaw[peds])])[:, None]
        local = np.concatenate([self._body[cars], self._cabin[cars], self._ped[peds]])
        z0 = np.concatenate([np.full(len(cars), 0.05), self._cabin_z0[cars], np.zeros(len(peds))])
        verts = np.stack([bx + local[..., 0] * c - local[..., 1] * s,
                          by + local[..., 0] * s + local[..., 1] * c,
                          z0[:, None] + local[..., 2]], -1).reshape(-1, 3).astype(np.float32)
        faces = self._faces[:12 * len(local)]
        self._face_agent = np.concatenate([
            np.repeat(cars, 12), np.repeat(cars, 12), np.repeat(peds, 12)]).astype(np.int64)
        scene = None
        if len(faces):
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
        self._scene = scene

    def agent_rays(self, t: int, near: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
        """Indices (sorted) of the rays of one revolution that can hit an agent `near` at sweep t,
        for a sensor at `origin` (3,) turned by `yaw` (rad) about z: every ray of a beam × azimuth
        cell that meets an agent's bounding cylinder (padded) — a superset of the rays that hit."""
        a = self.agents
        cover = self.lidar.cells(a.x[near, t], a.y[near, t], self._radius[near],
                                 a.size[near, 2] + _PAD_M, origin, yaw)
        return np.flatnonzero(cover)

    def _cast_rays(self, rays: np.ndarray, sel: np.ndarray | None = None):
        """(N, 6) float32 rays → t_hit (N,) float32 (inf: no hit), dynamic (N,) bool,
        primitive id (N,) uint32 (of the agents' scene where dynamic), normal (N, 3) float32.
        Only rays `sel` (default all) are cast against the agents."""
        rs = self._static.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        t_hit = rs["t_hit"].numpy().copy()
        prim = rs["primitive_ids"].numpy().copy()
        normal = rs["primitive_normals"].numpy().copy()
        dyn = np.zeros(len(t_hit), bool)
        if self._scene is not None and (sel is None or len(sel)):
            sub = rays if sel is None else np.take(rays, sel, axis=0)
            rd = self._scene.cast_rays(o3d.core.Tensor.from_numpy(sub), nthreads=self.nthreads)
            td = rd["t_hit"].numpy()
            nearer = td < (t_hit if sel is None else t_hit[sel])  # ties go to the static scene
            at = np.flatnonzero(nearer) if sel is None else sel[nearer]
            dyn[at] = True
            t_hit[at] = td[nearer]
            prim[at] = rd["primitive_ids"].numpy()[nearer]
            normal[at] = np.take(rd["primitive_normals"].numpy(), np.flatnonzero(nearer), axis=0)
        return t_hit, dyn, prim, normal

    def _cast(self, origin: np.ndarray, dirs: np.ndarray):
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
        t_hit, dyn, prim, _ = self._cast_rays(rays)
        hit = np.isfinite(t_hit)
        agent = np.full(len(t_hit), -1, np.int64)
        agent[dyn] = self._face_agent[prim[dyn]]
        return t_hit.astype(np.float64), hit, dyn, agent

    def sweep(self, t: int, rotation: np.ndarray, translation: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """Cast sweep t from the sensor pose (global_from_sensor rotation (3, 3), translation (3,))
        → (M, 5) float32 points (x, y, z, intensity, ring) in the sensor frame."""
        p = self.lidar.params
        a = self.agents
        d = np.hypot(a.x[:, t] - translation[0], a.y[:, t] - translation[1])
        near = np.flatnonzero((d < p.max_range_m + 10.0) & (a.kind != EGO))
        self._build(t, near)
        n = len(self.lidar.dirs)
        dirs = self.lidar.dirs32 @ rotation.T.astype(np.float32)  # (N, 3) global directions
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = translation.astype(np.float32)
        rays[:, 3:] = dirs
        sel = None  # rays cast against the agents: all, unless the sensor is only yawed
        if abs(rotation[2, 2] - 1.0) < 1e-9:
            yaw = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
            sel = self.agent_rays(t, near, translation, yaw)
        t_hit, dyn_all, prim_all, normal_all = self._cast_rays(rays, sel)
        drop_u = rng.random(n, dtype=np.float32)
        rel = np.minimum(t_hit, p.max_range_m) / p.max_range_m
        keep = (t_hit >= p.min_range_m) & (t_hit <= p.max_range_m)
        keep &= drop_u >= p.dropout * (1.0 + 3.0 * rel * rel)
        idx = np.flatnonzero(keep)
        r = t_hit[idx]
        prim = prim_all[idx]
        dyn = dyn_all[idx]
        dirs_g = np.take(dirs, idx, axis=0)
        # reflectivity: per static face (ground faces: by the material under the hit), per agent
        # face; float32 like the intensity arithmetic below
        face_rho = np.concatenate([self._face_rho, a.reflect[self._face_agent].astype(np.float32)])
        fid = prim.astype(np.int64)
        fid[dyn] += len(self._face_rho)
        rho = face_rho[fid]
        gi = np.flatnonzero(~dyn & self._face_ground[np.where(dyn, 0, prim)])
        if len(gi):
            gr = r[gi]
            gx = translation[0] + np.take(dirs_g[:, 0], gi) * gr
            gy = translation[1] + np.take(dirs_g[:, 1], gi) * gr
            rho[gi] = self._ground_lut[self.world.ground_material(gx, gy)]
        cos = np.abs(np.einsum("ij,ij->i", dirs_g, np.take(normal_all, idx, axis=0)))
        gain = rng.standard_normal(len(idx), dtype=np.float32) * np.float32(0.15)
        intensity = np.clip(np.round(255.0 * rho * (0.3 + 0.7 * cos) * np.exp(gain)), 0, 255)
        rr = r + rng.standard_normal(len(idx), dtype=np.float32) * np.float32(p.range_noise_m)
        out = np.empty((len(idx), 5), np.float32)
        np.multiply(np.take(self.lidar.dirs32, idx, axis=0), rr[:, None], out=out[:, :3])
        out[:, 3] = intensity
        out[:, 4] = np.take(self.lidar.ring, idx)
        return out

    def visibility(self, t: int, targets: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Fraction (K,) of 15 sample points of each target's box (centre, shrunk corners and
        face centres) whose line of sight from `origin` ends on the target itself. Uses the
        scene of the last `sweep` call, which must be sweep t."""
        a = self.agents
        if len(targets) == 0:
            return np.zeros(0)
        u = np.array([[0, 0, 0]] + [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
                     + [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
        u *= 0.4  # fractions of the size: points on a box shrunk to 80 %
        w, l, h = (a.size[targets, k][:, None] for k in range(3))
        yaw = a.yaw[targets, t][:, None]
        lx, ly = u[None, :, 0] * l, u[None, :, 1] * w
        px = a.x[targets, t][:, None] + lx * np.cos(yaw) - ly * np.sin(yaw)
        py = a.y[targets, t][:, None] + lx * np.sin(yaw) + ly * np.cos(yaw)
        pz = h / 2 + u[None, :, 2] * h
        pts = np.stack([px, py, np.broadcast_to(pz, px.shape)], -1).reshape(-1, 3)
        vec = pts - origin[None]
        dist = np.linalg.norm(vec, axis=1)
        t_hit, hit, dyn, agent = self._cast(origin, vec / dist[:, None])
        own = np.repeat(targets, len(u))
        seen = (dyn & (agent == own)) | ~hit | (t_hit >= dist - 0.05)
        return seen.reshape(len(targets), len(u)).mean(1)


def visibility_token(fraction: np.ndarray) -> np.ndarray:
    """nuScenes visibility levels: "1" 0–40 %, "2" 40–60 %, "3" 60–80 %, "4" 80–100 %."""
    return np.select([fraction <= 0.4, fraction <= 0.6, fraction <= 0.8], ["1", "2", "3"], "4")
