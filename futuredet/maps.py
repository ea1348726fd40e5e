"""The dataset's map as a BEV input channel (`model.map_channel`): the nuScenes `map` table's
semantic-prior mask (`maps/<token>.png`, foreground 255; `fd synth` writes its drivable area
there), rasterised onto the BEV grid of each keyframe.

A sample's map: samples.scene_token → `<dataroot>/<version>/scene.json` (log_token) →
`map.json` (the record whose `log_tokens` lists it) → its `filename`. The PNG is read by
nuscenes-devkit's `MapMask` at `map_resolution_m(grid)` (the devkit's nearest-neighbour resize
of the 0.1 m/px file), decoded once per file and process (`read_mask`, cached; `load_frames`
decodes it before any loader worker forks). Pixel ↔ global metres as `MapMask.to_pixel_coords`:
px = round(x / r), py = round(H − y / r) (row 0 is the map's north edge); outside the image is
off the mask.

Rasterising (`bev_raster`): the centre of every BEV cell, taken from the (augmented) keyframe
LiDAR frame back through the augmentation's inverse and the keyframe's LiDAR pose at z = 0,
is looked up in the mask, so the channel rotates, flips and scales with the points.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from futuredet.config import GridConfig
from pipeline.checkpoints import first_line
from pipeline.errors import FdInputError
from pipeline.io import read_json
from pipeline.workspace import Workspace

MAP_CHANNELS = 1  # the semantic-prior (drivable area) mask


def map_resolution_m(grid: GridConfig) -> float:
    """The mask's resolution (m/px): the grid's cell size, at least the files' 0.1 m."""
    return max(0.1, grid.pillar_m)


@dataclass(frozen=True, eq=False)
class MapLayer:
    """A decoded map mask: on (H, W) bool, row 0 north; resolution_m per pixel."""

    on: np.ndarray
    resolution_m: float

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """(K, 2) global x, y (m) → (K,) bool: on the mask (False outside the image)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        h, w = self.on.shape
        px = np.round(xy[:, 0] * (1.0 / self.resolution_m)).astype(np.int64)
        py = np.round(xy[:, 1] * (-1.0 / self.resolution_m) + h).astype(np.int64)
        inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        out = np.zeros(len(xy), dtype=bool)
        out[inside] = self.on[py[inside], px[inside]]
        return out


@functools.lru_cache(maxsize=8)
def read_mask(path: Path, resolution_m: float) -> MapLayer:
    """The map PNG at `path` through the devkit's `MapMask` (foreground 255), cached per
    (file, resolution). Raises FdInputError for a missing or undecodable file."""
    from nuscenes.utils.map_mask import MapMask  # imports cv2; only with the map on

    path = Path(path)
    if not path.is_file():
        raise FdInputError(f"model.map_channel: map file {path} not found")
    try:
        mask = MapMask(str(path), resolution=resolution_m).mask()
    except Exception as exc:  # PIL / numpy errors of a corrupt or odd file
        raise FdInputError(f"model.map_channel: cannot read map file {path}: "
                           f"{first_line(exc)}") from exc
    if mask.ndim != 2:
        raise FdInputError(f"model.map_channel: map file {path} is not a one-channel mask")
    return MapLayer(mask == 255, resolution_m)


def scene_map_files(ws: Workspace) -> dict[str, Path]:
    """scene_token → map PNG path, from the dataset's scene.json and map.json (the files are
    not checked here). Raises FdInputError when a table is missing or malformed."""
    rec = ws.prepare_config()
    tables = ws.dataroot / str(rec.get("version") or rec["config"]["version"])
    scenes = read_json(tables / "scene.json", "scene table (model.map_channel)")
    maps = read_json(tables / "map.json", "map table (model.map_channel)")
    try:
        log_map = {log: m["filename"] for m in maps for log in m["log_tokens"]}
        return {s["token"]: ws.dataroot / log_map[s["log_token"]] for s in scenes
                if s["log_token"] in log_map}
    except (KeyError, TypeError) as exc:
        raise FdInputError(f"model.map_channel: {tables}/scene.json or map.json lacks "
                           f"{first_line(exc)}") from exc


def sample_map_files(ws: Workspace, scene_tokens: np.ndarray, grid: GridConfig) -> list[Path]:
    """(n,) samples' scene tokens → their map file each, decoded into `read_mask`'s cache.
    Raises FdInputError naming a scene without a map or a map file missing / unreadable."""
    files = scene_map_files(ws)
    out = []
    for tok in scene_tokens.tolist():
        if tok not in files:
            raise FdInputError(f"model.map_channel: scene {tok} has no map record in "
                               f"{ws.dataroot}")
        out.append(files[tok])
    for path in sorted(set(out)):
        read_mask(path, map_resolution_m(grid))
    return out


def cell_centres(grid: GridConfig) -> np.ndarray:
    """(ny·nx, 2) x, y (m) of the BEV cell centres, row-major (row = y)."""
    xs = grid.x_min_m + (np.arange(grid.nx) + 0.5) * grid.pillar_m
    ys = grid.y_min_m + (np.arange(grid.ny) + 0.5) * grid.pillar_m
    cx, cy = np.meshgrid(xs, ys)
    return np.stack([cx.ravel(), cy.ravel()], 1)


def lidar_to_global_xy(xy: np.ndarray, lidar_to_global: np.ndarray) -> np.ndarray:
    """(K, 2) keyframe LiDAR x, y (at z = 0) → (K, 2) global x, y."""
    m = np.asarray(lidar_to_global, dtype=np.float64)
    return np.asarray(xy, dtype=np.float64) @ m[:2, :2].T + m[:2, 3]


def bev_raster(layer: MapLayer, lidar_to_global: np.ndarray, grid: GridConfig,
               aug: np.ndarray | None = None) -> np.ndarray:
    """(MAP_CHANNELS, ny, nx) float32 0/1: the mask at each BEV cell centre of the keyframe
    grid; `aug` (2, 2) is the BEV augmentation applied to the points (`GlobalAug.matrix`)."""
    c = cell_centres(grid)
    if aug is not None:
        c = c @ np.linalg.inv(np.asarray(aug, dtype=np.float64)).T
    on = layer.lookup(lidar_to_global_xy(c, lidar_to_global))
    return on.reshape(MAP_CHANNELS, grid.ny, grid.nx).astype(np.float32)


def frame_layer(frame, grid: GridConfig) -> MapLayer:
    """The decoded mask of a `futuredet.frames.Frame` loaded with the map on."""
    if frame.map_file is None:
        raise ValueError(f"frame {frame.sample_token} was loaded without model.map_channel")
    return read_mask(frame.map_file, map_resolution_m(grid))
