"""A spinning LiDAR ray-cast with open3d's `RaycastingScene` against the ground, buildings,
poles, vehicles and pedestrians: occlusion, range noise, range-dependent dropouts, intensity.

Each sweep is cast at one instant (the sweep timestamp): the ego and agents' motion during
the 50 ms revolution is ignored (no rolling-shutter skew). The ego body is not in the scene
(like a mast-mounted sensor, it neither returns nor occludes); returns closer than
`min_range_m` are dropped.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pipeline.synth.agents import EGO, PED, Agents
from pipeline.synth.config import LidarParams
from pipeline.synth.world import GRASS, ROAD, SIDEWALK, World, box_mesh, static_mesh

GROUND_REFLECT = {GRASS: 0.12, ROAD: 0.07, SIDEWALK: 0.2}
BUILDING_REFLECT, POLE_REFLECT = 0.35, 0.5
CAR_TRIS, PED_TRIS = 24, 12


class Lidar:
    """Ray directions of one revolution in the sensor frame (x right, y forward, z up, as
    nuScenes' LIDAR_TOP): dirs (N, 3) unit float64, ring (N,) beam index (0 = lowest)."""

    def __init__(self, params: LidarParams):
        self.params = params
        el = np.deg2rad(np.linspace(params.elevation_min_deg, params.elevation_max_deg, params.beams))
        az = np.linspace(0.0, 2 * np.pi, params.azimuth_steps, endpoint=False)
        E, A = np.meshgrid(el, az, indexing="ij")
        self.dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        self.dirs32 = self.dirs.astype(np.float32)
        self.ring = np.repeat(np.arange(params.beams, dtype=np.float32), params.azimuth_steps)


class SceneCaster:
    """Casts sweeps of one scene: the static mesh is converted once, agents every sweep."""

    def __init__(self, world: World, agents: Agents, lidar: Lidar, nthreads: int = 0):
        self.world, self.agents, self.lidar, self.nthreads = world, agents, lidar, nthreads
        v, f, kind = static_mesh(world)
        # the static scene is built (and its BVH committed) once; agents get a small scene per
        # sweep, and each ray takes the nearer of the two hits
        self._static = o3d.t.geometry.RaycastingScene()
        self._static.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        self._skind = kind
        self._ground_lut = np.array([GROUND_REFLECT[GRASS], GROUND_REFLECT[ROAD],
                                     GROUND_REFLECT[SIDEWALK]], np.float32)
        self._scene = None
        self._face_agent = np.zeros(0, np.int64)

    def _build(self, t: int, near: np.ndarray) -> None:
        """RaycastingScene with the static mesh (geometry 0) and agents `near` at sweep t (1)."""
        a = self.agents
        cars = near[a.kind[near] != PED]
        peds = near[a.kind[near] == PED]
        x, y, yaw, size = a.x[:, t], a.y[:, t], a.yaw[:, t], a.size
        w, l, h = size[cars, 0], size[cars, 1], size[cars, 2]
        bv, bf = box_mesh(x[cars], y[cars], 0.05, l, w, 0.6 * h - 0.05, yaw[cars])
        back = -0.05 * l
        cx, cy = x[cars] + back * np.cos(yaw[cars]), y[cars] + back * np.sin(yaw[cars])
        cv, cf = box_mesh(cx, cy, 0.6 * h, 0.55 * l, 0.92 * w, 0.4 * h, yaw[cars])
        pv, pf = box_mesh(x[peds], y[peds], 0.0, 0.8 * size[peds, 1], 0.8 * size[peds, 0],
                          size[peds, 2], yaw[peds])
        verts = np.concatenate([bv, cv, pv]).astype(np.float32)
        faces = np.concatenate([bf, cf + len(bv), pf + len(bv) + len(cv)]).astype(np.uint32)
        nb = len(cars) * 12
        self._face_agent = np.concatenate([
            np.repeat(cars, 12), np.repeat(cars, 12), np.repeat(peds, 12)]).astype(np.int64)
        assert len(self._face_agent) == len(faces) and nb == len(bf)
        scene = None
        if len(faces):
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
        self._scene = scene

    def _cast_rays(self, rays: np.ndarray):
        """(N, 6) float32 rays → t_hit (N,) float32 (inf: no hit), dynamic (N,) bool,
        primitive id (N,) int64, normal (N, 3) float32."""
        rt = o3d.core.Tensor.from_numpy(rays)
        rs = self._static.cast_rays(rt, nthreads=self.nthreads)
        t_hit = rs["t_hit"].numpy()
        prim = rs["primitive_ids"].numpy().astype(np.int64)
        normal = rs["primitive_normals"].numpy()
        dyn = np.zeros(len(t_hit), bool)
        if self._scene is not None:
            rd = self._scene.cast_rays(rt, nthreads=self.nthreads)
            td = rd["t_hit"].numpy()
            dyn = td < t_hit
            t_hit = np.where(dyn, td, t_hit)
            prim = np.where(dyn, rd["primitive_ids"].numpy(), prim)
            normal = np.where(dyn[:, None], rd["primitive_normals"].numpy(), normal)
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
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = translation
        rays[:, 3:] = self.lidar.dirs32 @ rotation.T.astype(np.float32)
        t_hit, dyn_all, prim_all, normal_all = self._cast_rays(rays)
        drop_u = rng.random(n, dtype=np.float32)
        rel = np.minimum(t_hit, p.max_range_m) / p.max_range_m
        keep = (t_hit >= p.min_range_m) & (t_hit <= p.max_range_m)
        keep &= drop_u >= p.dropout * (1.0 + 3.0 * rel * rel)
        idx = np.flatnonzero(keep)
        r = t_hit[idx]
        prim = prim_all[idx]
        normal = normal_all[idx]
        dirs_g = rays[idx, 3:]
        rho = np.empty(len(idx), np.float32)
        dyn = dyn_all[idx]
        stat = ~dyn
        kind = self._skind[prim[stat]]
        rho_s = np.where(kind == 1, BUILDING_REFLECT, POLE_REFLECT).astype(np.float32)
        ground = kind == 0
        if ground.any():
            gi = np.flatnonzero(stat)[ground]
            gx = translation[0] + dirs_g[gi, 0] * r[gi]
            gy = translation[1] + dirs_g[gi, 1] * r[gi]
            rho_s[ground] = self._ground_lut[self.world.ground_material(gx, gy)]
        rho[stat] = rho_s
        rho[dyn] = a.reflect[self._face_agent[prim[dyn]]]
        cos = np.abs(np.einsum("ij,ij->i", dirs_g, normal))
        gain = rng.standard_normal(len(idx), dtype=np.float32) * np.float32(0.15)
        intensity = np.clip(np.round(255.0 * rho * (0.3 + 0.7 * cos) * np.exp(gain)), 0, 255)
        rr = r + rng.standard_normal(len(idx), dtype=np.float32) * np.float32(p.range_noise_m)
        out = np.empty((len(idx), 5), np.float32)
        out[:, :3] = self.lidar.dirs32[idx] * rr[:, None]
        out[:, 3] = intensity
        out[:, 4] = self.lidar.ring[idx]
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
