"""A bird's-eye-view picture of one keyframe: roads, buildings, LiDAR points, annotated boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.geometry import bev_corners
from pipeline.synth.agents import CAR, EGO
from pipeline.synth.config import KEYFRAME_EVERY, SynthConfig
from pipeline.synth.labels import annotated_keyframes
from pipeline.synth.lidar import Lidar, SceneCaster
from pipeline.synth.world import SIDEWALK_INNER_M, SIDEWALK_OUTER_M
from pipeline.synth.writer import LIDAR_TRANSLATION, scene_rngs, simulate_scene, yaw_matrix


def render_preview(config: SynthConfig, path: Path, scene: int = 0, keyframe: int | None = None,
                   half_extent_m: float = 50.0) -> Path:
    """Draw keyframe `keyframe` (default: the middle one) of scene `scene` to a PNG at `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    world, agents = simulate_scene(config, scene)
    k = config.n_keyframes // 2 if keyframe is None else keyframe
    t = k * KEYFRAME_EVERY
    _, noise = scene_rngs(config, scene)
    caster = SceneCaster(world, agents, Lidar(config.lidar))
    r_e = yaw_matrix(float(agents.yaw[EGO, t]))
    origin = np.array([agents.x[EGO, t], agents.y[EGO, t], 0.0]) + r_e @ np.asarray(LIDAR_TRANSLATION)
    rot = r_e @ yaw_matrix(-np.pi / 2)
    pts = caster.sweep(t, rot, origin, noise)
    xyz = pts[:, :3].astype(np.float64) @ rot.T + origin
    ann = annotated_keyframes(agents, config)[:, k]

    fig, ax = plt.subplots(figsize=(10, 10), dpi=110)
    ax.set_facecolor("#e8efe0")
    for poly in getattr(world.road, "geoms", [world.road]):
        ax.add_patch(MplPolygon(np.asarray(poly.exterior.coords), color="#c9c9c9", lw=0))
        for hole in poly.interiors:
            ax.add_patch(MplPolygon(np.asarray(hole.coords), color="#e8efe0", lw=0))
    for blk in world.blocks:
        walk = blk.buffer(-SIDEWALK_INNER_M).difference(blk.buffer(-SIDEWALK_OUTER_M))
        for poly in getattr(walk, "geoms", [walk]):
            ax.add_patch(MplPolygon(np.asarray(poly.exterior.coords), color="#dedad2", lw=0))
            for hole in poly.interiors:
                ax.add_patch(MplPolygon(np.asarray(hole.coords), color="#e8efe0", lw=0))
    for line in world.centrelines:
        c = np.asarray(line.coords)
        ax.plot(c[:, 0], c[:, 1], color="white", lw=0.8, ls=(0, (4, 4)))
    b = world.buildings
    for corners in bev_corners(b[:, 0], b[:, 1], b[:, 3], b[:, 2], b[:, 4]):
        ax.add_patch(MplPolygon(corners, color="#8a7f72", alpha=0.6, lw=0))
    z = np.clip(xyz[:, 2], -0.2, 4.0)
    low = z < 0.2  # ground returns small, everything else larger on top
    ax.scatter(xyz[low, 0], xyz[low, 1], c="#5a5a8a", s=0.4, lw=0)
    sc = ax.scatter(xyz[~low, 0], xyz[~low, 1], c=z[~low], s=1.6, cmap="turbo", vmin=0.2, vmax=4.0,
                    lw=0)
    fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.01, label="point height above ground (m)")
    for n in range(len(agents)):
        if n != EGO and not ann[n]:
            continue
        w, l = agents.size[n, 0], agents.size[n, 1]
        x, y, yaw = agents.x[n, t], agents.y[n, t], agents.yaw[n, t]
        corners = bev_corners(x, y, w, l, yaw)[0]
        color = ("#1a9641" if n == EGO else "#888888" if agents.parked[n]
                 else "#2b6cd6" if agents.kind[n] == CAR else "#d7301f")
        ax.add_patch(MplPolygon(corners, fill=False, ec=color, lw=1.4))
        sp = agents.speed[n, t]
        ax.arrow(x, y, np.cos(yaw) * (0.6 * l + sp * 0.5), np.sin(yaw) * (0.6 * l + sp * 0.5),
                 color=color, lw=0.8, head_width=0.6 if agents.kind[n] == CAR else 0.3)
    ex, ey = agents.x[EGO, t], agents.y[EGO, t]
    ax.set_xlim(ex - half_extent_m, ex + half_extent_m)
    ax.set_ylim(ey - half_extent_m, ey + half_extent_m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, global)")
    ax.set_ylabel("y (m, global)")
    ax.set_title(f"fd synth — scene {scene}, keyframe {k} ({config.motion_mix.value}): "
                 f"{len(pts)} points; green ego, blue moving car, grey parked, red pedestrian",
                 fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
