"""One scene → its nuScenes table records and point files; the dataset → the 13 tables.

Tokens are 32-hex MD5 digests of (seed, version, scene index, record kind, ids): stable for a
seed, unique across scenes. Every sweep's ego_pose token equals its sample_data token (as in
nuScenes); a non-keyframe sweep's `sample_token` is the next keyframe's sample (as in nuScenes).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.synth.agents import CAR, EGO, PED, Agents, make_agents
from pipeline.synth.config import KEYFRAME_EVERY, SWEEP_US, SynthConfig
from pipeline.synth.labels import annotated_keyframes
from pipeline.synth.world import World, make_world, map_mask_png

LIDAR = "LIDAR_TOP"
# nuScenes LIDAR_TOP mounting: translation as in nuScenes; rotation a pure −90° yaw (nuScenes'
# convention without its ~1° tilt): sensor x = ego right, sensor y = ego forward.
LIDAR_TRANSLATION = [0.943713, 0.0, 1.84023]
LIDAR_ROTATION = [float(np.cos(-np.pi / 4)), 0.0, 0.0, float(np.sin(-np.pi / 4))]
T0_US = 1_600_000_000_000_000  # 2020-09-13, first scene's first sweep
SCENE_GAP_US = 60_000_000

CATEGORIES = {
    "vehicle.car": "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, "
                   "wagons, vans, mini-vans, SUVs and jeeps.",
    "human.pedestrian.adult": "Adult subcategory.",
}
ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has "
                       "an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate "
                      "intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
VISIBILITY = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]
TABLE_NAMES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
               "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")
SCENE_TABLES = ("scene", "log", "map", "calibrated_sensor", "ego_pose", "sample", "sample_data",
                "sample_annotation", "instance")


def token(config: SynthConfig, *parts) -> str:
    key = "|".join(str(p) for p in (config.seed, config.version) + parts)
    return hashlib.md5(key.encode()).hexdigest()


def scene_name(index: int) -> str:
    return f"synth-{index:04d}"


def scene_rngs(config: SynthConfig, index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent streams for (world + agents, LiDAR noise) of scene `index`."""
    return (np.random.default_rng(np.random.SeedSequence([config.seed, index, 0])),
            np.random.default_rng(np.random.SeedSequence([config.seed, index, 1])))


def simulate_scene(config: SynthConfig, index: int) -> tuple[World, Agents]:
    """The world and agents of scene `index` (no ray casting)."""
    rng, _ = scene_rngs(config, index)
    world = make_world(rng)
    return world, make_agents(world, config, rng)


def global_tables(config: SynthConfig) -> dict[str, list[dict]]:
    sensor = [{"token": token(config, "sensor", LIDAR), "channel": LIDAR, "modality": "lidar"}]
    category = [{"token": token(config, "category", n), "name": n, "description": d}
                for n, d in CATEGORIES.items()]
    attribute = [{"token": token(config, "attribute", n), "name": n, "description": d}
                 for n, d in ATTRIBUTES.items()]
    visibility = [{"token": t, "level": lv, "description": d} for t, lv, d in VISIBILITY]
    return {"sensor": sensor, "category": category, "attribute": attribute, "visibility": visibility}


def _quat_yaw(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Box.corners' unit corners (devkit order: the first four face forward)
_CORNER_X = np.array([1, 1, 1, 1, -1, -1, -1, -1])
_CORNER_Y = np.array([1, -1, -1, 1, 1, -1, -1, 1])
_CORNER_Z = np.array([1, 1, -1, -1, 1, 1, -1, -1])


def _points_in_box(center: np.ndarray, size, orientation, points: np.ndarray) -> np.ndarray:
    """nuscenes-devkit `points_in_box(Box(center, size, orientation), points)` (points (3, n)
    → (n,) bool), repeated operation for operation so that it gives the same floats:
    `Box.corners`, then the projections on three edges from corner 0."""
    w, l, h = np.array(size) * 1.0
    corners = np.vstack((l / 2 * _CORNER_X, w / 2 * _CORNER_Y, h / 2 * _CORNER_Z))
    corners = np.dot(orientation.rotation_matrix, corners)
    x, y, z = center
    corners[0, :] = corners[0, :] + x
    corners[1, :] = corners[1, :] + y
    corners[2, :] = corners[2, :] + z
    p1 = corners[:, 0]
    i, j, k = corners[:, 4] - p1, corners[:, 1] - p1, corners[:, 3] - p1
    v = points - p1.reshape((-1, 1))
    iv, jv, kv = np.dot(i, v), np.dot(j, v), np.dot(k, v)
    mask_x = np.logical_and(0 <= iv, iv <= np.dot(i, i))
    mask_y = np.logical_and(0 <= jv, jv <= np.dot(j, j))
    mask_z = np.logical_and(0 <= kv, kv <= np.dot(k, k))
    return np.logical_and(np.logical_and(mask_x, mask_y), mask_z)


def _box_in_sensor(ann: dict, pose: dict):
    """(centre (3,), orientation Quaternion) of the annotation's box in the keyframe's LiDAR
    frame, as `NuScenes.get_sample_data` moves it: `Box(translation, size, rotation)`,
    translate(−ego translation), rotate(ego rotation⁻¹), translate(−sensor translation),
    rotate(sensor rotation⁻¹)."""
    from pyquaternion import Quaternion

    center = np.array(ann["translation"])
    orientation = Quaternion(ann["rotation"])
    for t, r in ((pose["translation"], pose["rotation"]), (LIDAR_TRANSLATION, LIDAR_ROTATION)):
        center += -np.array(t)
        q = Quaternion(r).inverse
        center = np.dot(q.rotation_matrix, center)
        orientation = q * orientation
    return center, orientation


def _lidar_counts(points: np.ndarray, pose: dict, anns: list[dict]) -> list[int]:
    """num_lidar_pts exactly as the devkit counts them: `points_in_box` of the box that
    `NuScenes.get_sample_data` returns (in the keyframe's LiDAR frame, float64) on the points
    of the keyframe's file as LidarPointCloud reads them ((3, M) float32, the sensor frame:
    `points` (M, 5) float32 as written). The devkit's arithmetic is repeated rather than
    imported (importing nuscenes costs seconds per worker); tests compare with the devkit."""
    xyz = points[:, :3].T
    order = np.argsort(xyz[0])
    xs = xyz[0][order]
    out = []
    for ann in anns:
        c, orientation = _box_in_sensor(ann, pose)
        reach = 0.5 * float(np.linalg.norm(ann["size"])) + 0.5
        # a superset of the box's points, in file order; points_in_box is element-wise, so the
        # count is exact
        cand = order[np.searchsorted(xs, c[0] - reach):np.searchsorted(xs, c[0] + reach)]
        near = np.sort(cand[np.abs(xyz[1, cand] - c[1]) < reach])
        out.append(int(_points_in_box(c, ann["size"], orientation, xyz[:, near]).sum())
                   if len(near) else 0)
    return out


@dataclass(frozen=True)
class SceneStats:
    sweeps: int
    points: int
    bytes: int


def generate_scene(config: SynthConfig, index: int, root: Path, nthreads: int = 0,
                   tick=None) -> tuple[dict[str, list[dict]], SceneStats]:
    """Simulate and cast scene `index`, writing point files and its map under `root`
    (samples/LIDAR_TOP, sweeps/LIDAR_TOP, maps). Returns its table records and stats.
    `tick(n)` is called as sweeps complete; `nthreads` are open3d's ray-casting threads (0: all
    cores)."""
    from threadpoolctl import threadpool_limits

    # the per-sweep matrix products are tiny ((32000, 3) @ (3, 3)): BLAS threads cost ~6× the
    # CPU time they save, and with 2 workers they oversubscribe the cores (same results)
    with threadpool_limits(limits=1, user_api="blas"):
        return _generate_scene(config, index, root, nthreads, tick)


def _generate_scene(config: SynthConfig, index: int, root: Path, nthreads: int,
                    tick) -> tuple[dict[str, list[dict]], SceneStats]:
    from pipeline.synth.lidar import Lidar, SceneCaster, visibility_token  # open3d: slow to load

    world, agents = simulate_scene(config, index)
    _, noise_rng = scene_rngs(config, index)
    annotated = annotated_keyframes(agents, config)
    name = scene_name(index)
    tok = lambda *p: token(config, index, *p)
    log_name = f"synth-s{config.seed}-{index:04d}"
    scene_tok, log_tok, map_tok, cs_tok = tok("scene"), tok("log"), tok("map"), tok("calib")
    cat_tok = {CAR: token(config, "category", "vehicle.car"),
               PED: token(config, "category", "human.pedestrian.adult")}
    attr_tok = {n: token(config, "attribute", n) for n in ATTRIBUTES}
    T, K = config.n_sweeps, config.n_keyframes
    t0 = T0_US + index * ((T - 1) * SWEEP_US + SCENE_GAP_US)

    for sub in ("samples/" + LIDAR, "sweeps/" + LIDAR, "maps"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "maps" / f"{map_tok}.png").write_bytes(map_mask_png(world))

    sample_tok = [tok("sample", k) for k in range(K)]
    sd_tok = [tok("sd", t) for t in range(T)]
    ann_tok = lambda n, k: tok("ann", n, k)
    agent_ids = np.flatnonzero(annotated.any(1))

    caster = SceneCaster(world, agents, Lidar(config.lidar), nthreads=nthreads)
    r_cs = yaw_matrix(-np.pi / 2)
    t_cs = np.asarray(LIDAR_TRANSLATION)
    ego_pose, sample_data, samples, annotations = [], [], [], []
    n_points = n_bytes = 0
    for t in range(T):
        ts = t0 + t * SWEEP_US
        yaw = float(agents.yaw[EGO, t])
        pose = {"token": sd_tok[t], "timestamp": ts, "rotation": _quat_yaw(yaw),
                "translation": [float(agents.x[EGO, t]), float(agents.y[EGO, t]), 0.0]}
        ego_pose.append(pose)
        r_e = yaw_matrix(yaw)
        origin = np.asarray(pose["translation"]) + r_e @ t_cs
        pts = caster.sweep(t, r_e @ r_cs, origin, noise_rng)
        key = t % KEYFRAME_EVERY == 0
        k = t // KEYFRAME_EVERY if key else t // KEYFRAME_EVERY + 1
        folder = "samples" if key else "sweeps"
        filename = f"{folder}/{LIDAR}/{log_name}__{LIDAR}__{ts}.pcd.bin"
        pts.tofile(root / filename)  # one write of the contiguous (M, 5) float32 rows
        n_points += len(pts)
        n_bytes += pts.nbytes
        sample_data.append({
            "token": sd_tok[t], "sample_token": sample_tok[k], "ego_pose_token": sd_tok[t],
            "calibrated_sensor_token": cs_tok, "timestamp": ts, "fileformat": "pcd",
            "is_key_frame": key, "height": 0, "width": 0, "filename": filename,
            "prev": sd_tok[t - 1] if t > 0 else "", "next": sd_tok[t + 1] if t + 1 < T else ""})
        if key:
            samples.append({"token": sample_tok[k], "timestamp": ts,
                            "prev": sample_tok[k - 1] if k > 0 else "",
                            "next": sample_tok[k + 1] if k + 1 < K else "",
                            "scene_token": scene_tok})
            ids = np.flatnonzero(annotated[:, k])
            vis = visibility_token(caster.visibility(t, ids, origin))
            anns = []
            for n, v in zip(ids, vis):
                w, l, h = (float(s) for s in agents.size[n])
                speed = float(agents.speed[n, t])
                if agents.kind[n] == CAR:
                    attr = "vehicle.parked" if agents.parked[n] else (
                        "vehicle.moving" if speed > 0.5 else "vehicle.stopped")
                else:
                    attr = "pedestrian.moving" if speed > 0.3 else "pedestrian.standing"
                anns.append({
                    "token": ann_tok(n, k), "sample_token": sample_tok[k],
                    "instance_token": tok("instance", n), "visibility_token": str(v),
                    "attribute_tokens": [attr_tok[attr]],
                    "translation": [float(agents.x[n, t]), float(agents.y[n, t]), h / 2],
                    "size": [w, l, h], "rotation": _quat_yaw(float(agents.yaw[n, t])),
                    "prev": ann_tok(n, k - 1) if k > 0 and annotated[n, k - 1] else "",
                    "next": ann_tok(n, k + 1) if k + 1 < K and annotated[n, k + 1] else "",
                    "num_lidar_pts": 0, "num_radar_pts": 0})
            for ann, c in zip(anns, _lidar_counts(pts, pose, anns)):
                ann["num_lidar_pts"] = c
            annotations += anns
        if tick is not None:
            tick(1)

    instances = []
    for n in agent_ids:
        ks = np.flatnonzero(annotated[n])
        instances.append({"token": tok("instance", n), "category_token": cat_tok[int(agents.kind[n])],
                          "nbr_annotations": len(ks),
                          "first_annotation_token": ann_tok(n, int(ks[0])),
                          "last_annotation_token": ann_tok(n, int(ks[-1]))})
    n_cars = int(((agents.kind == CAR) & annotated.any(1)).sum())
    n_peds = int(((agents.kind == PED) & annotated.any(1)).sum())
    tables = {
        "scene": [{"token": scene_tok, "log_token": log_tok, "nbr_samples": K,
                   "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                   "name": name,
                   "description": f"fd synth ({config.motion_mix.value}): {n_cars} cars, "
                                  f"{n_peds} pedestrians"}],
        "log": [{"token": log_tok, "logfile": log_name, "vehicle": "synth",
                 "date_captured": "2020-09-13", "location": "synth-city"}],
        "map": [{"category": "semantic_prior", "token": map_tok,
                 "filename": f"maps/{map_tok}.png", "log_tokens": [log_tok]}],
        "calibrated_sensor": [{"token": cs_tok, "sensor_token": token(config, "sensor", LIDAR),
                               "translation": LIDAR_TRANSLATION, "rotation": LIDAR_ROTATION,
                               "camera_intrinsic": []}],
        "ego_pose": ego_pose, "sample": samples, "sample_data": sample_data,
        "sample_annotation": annotations, "instance": instances,
    }
    return tables, SceneStats(sweeps=T, points=n_points, bytes=n_bytes)


def dump_table(records: list[dict]) -> bytes:
    return (json.dumps(records, indent=0) + "\n").encode()


def table_chunk(records: list[dict]) -> str:
    """One scene's share of a `dump_table` file. With indent=0 no nesting level is indented, so
    a table file is "[", newline, the scenes' chunks joined by comma-newline, newline, "]": the
    workers encode their scenes in parallel and `join_chunks` only concatenates."""
    return json.dumps(records, indent=0)[2:-2] if records else ""


def join_chunks(chunks: list[str]) -> bytes:
    """`dump_table` of the concatenated records of `chunks` (from `table_chunk`)."""
    body = ",\n".join(c for c in chunks if c)
    return ("[\n" + body + "\n]\n" if body else "[]\n").encode()
