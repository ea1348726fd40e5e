"""The static world of one scene: a road grid with curves and junctions, kerbside parking,
sidewalks, parking lots, buildings and poles, plus its map raster and triangle mesh.

Layout (metres, global frame = map frame, z up, ground at z = 0): 4 × 4 junction nodes on
jittered grid lines 90–130 m apart. The outer ring is a rounded rectangle (corner curves of
radius `CORNER_RADIUS`); inner lines meet it in T-junctions and cross in 4-way junctions.
Every road has two 3.5 m lanes per direction (right-hand traffic); a cross-section from the
centreline: lanes to 7 m, a kerbside parking strip to 9.5 m, a sidewalk to 12.5 m, poles on
its kerb side, buildings (or a parking lot) from 14 m inwards.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box
from shapely.geometry.polygon import orient

from pipeline.geometry import bev_corners

GRID = 4  # junction nodes per side
MARGIN_M = 60.0  # map border around the road grid
ROAD_HALF_WIDTH_M = 7.0
LANE_OFFSETS_M = (1.75, 5.25)  # right of the road centreline: inner, outer lane
PARKING_OFFSET_M = 8.3
SIDEWALK_INNER_M, SIDEWALK_OUTER_M = 9.5, 12.5
SIDEWALK_CENTRE_M = 11.0
POLE_OFFSET_M = 9.8
BUILDING_SETBACK_M = 14.0
TURN_RADIUS_M = 14.0  # centreline fillet through a junction (right lane 8.75 m, left 15.75 m)
CORNER_RADIUS_M = 35.0  # the outer ring's corner curves
MAP_RES_M = 0.1  # devkit MapMask resolution
MATERIAL_RES_M = 0.5

# ground materials (index into REFLECTIVITY in lidar.py)
GRASS, ROAD, SIDEWALK = 0, 1, 2

DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # E, N, W, S: heading index h, left = h + 1


@dataclass(frozen=True, eq=False)
class World:
    """Static geometry of one scene. Arrays are float64 metres unless noted."""

    xs: np.ndarray  # (GRID,) x of the north–south grid lines
    ys: np.ndarray  # (GRID,) y of the east–west grid lines
    extent_m: float  # the map covers [0, extent_m]²
    centrelines: tuple  # shapely LineStrings of road centrelines
    road: Polygon  # drivable area (shapely)
    blocks: tuple  # shapely Polygons between the roads
    buildings: np.ndarray  # (B, 6): cx, cy, length along, width across, yaw_rad, height
    parking_slots: np.ndarray  # (P, 3): x, y, yaw_rad (kerbside and lot slots)
    kerbside: np.ndarray  # (P,) bool: slot is kerbside (else in a parking lot)
    sidewalk_loops: tuple  # (M_i, 2) closed rings along the sidewalk centres, one per block
    poles: np.ndarray  # (Q, 2) positions; 0.3 m square, 4 m tall
    material: np.ndarray  # (H, W) uint8 ground material on a MATERIAL_RES_M grid, row = y

    def node(self, i: int, j: int) -> np.ndarray:
        return np.array([self.xs[i], self.ys[j]])

    def is_corner(self, i: int, j: int) -> bool:
        return i in (0, GRID - 1) and j in (0, GRID - 1)

    def exits(self, i: int, j: int) -> list[int]:
        """Heading indices that leave node (i, j) along a road."""
        out = []
        for h, (dx, dy) in enumerate(DIRS):
            if 0 <= i + dx < GRID and 0 <= j + dy < GRID:
                out.append(h)
        return out

    def ground_material(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Material index of ground points (N,) → (N,) uint8."""
        h, w = self.material.shape
        c = np.clip((x / MATERIAL_RES_M).astype(np.int64), 0, w - 1)
        r = np.clip((y / MATERIAL_RES_M).astype(np.int64), 0, h - 1)
        return self.material[r, c]


def make_world(rng: np.random.Generator) -> World:
    """Draw one scene's static world."""
    xs = MARGIN_M + np.concatenate([[0.0], np.cumsum(rng.uniform(90.0, 130.0, GRID - 1))])
    ys = MARGIN_M + np.concatenate([[0.0], np.cumsum(rng.uniform(90.0, 130.0, GRID - 1))])
    extent = float(max(xs[-1], ys[-1]) + MARGIN_M)

    ring = box(xs[0], ys[0], xs[-1], ys[-1]).buffer(-CORNER_RADIUS_M).buffer(
        CORNER_RADIUS_M, quad_segs=24)
    lines = [LineString(ring.exterior.coords)]
    lines += [LineString([(x, ys[0]), (x, ys[-1])]) for x in xs[1:-1]]
    lines += [LineString([(xs[0], y), (xs[-1], y)]) for y in ys[1:-1]]
    network = shapely.unary_union(lines)
    road = network.buffer(ROAD_HALF_WIDTH_M, cap_style="flat")
    blocks = tuple(orient(p, 1.0) for p in shapely.get_parts(shapely.polygonize([network])))
    blocks = tuple(sorted(blocks, key=lambda p: (round(p.centroid.y), round(p.centroid.x))))

    buildings, slots, loops, poles = [], [_kerb_slots(xs, ys)], [], []
    for blk in blocks:
        inner = blk.buffer(-BUILDING_SETBACK_M)
        if inner.is_empty:
            continue
        if rng.random() < 0.2:
            slots.append(_lot_slots(inner))
        else:
            buildings.append(_buildings_along(inner, rng))
        walk = blk.buffer(-(SIDEWALK_CENTRE_M + 2.0)).buffer(2.0, quad_segs=8)
        loops.append(np.asarray(orient(walk, 1.0).exterior.coords)[:-1])
        kerb = np.asarray(blk.buffer(-POLE_OFFSET_M).exterior.coords)
        poles.append(_resample(kerb, rng.uniform(18.0, 30.0))[1:])

    material = _material_raster(extent, road, blocks)
    return World(
        xs=xs, ys=ys, extent_m=extent, centrelines=tuple(lines), road=road, blocks=blocks,
        buildings=np.concatenate(buildings) if buildings else np.zeros((0, 6)),
        parking_slots=np.concatenate(slots), sidewalk_loops=tuple(loops),
        kerbside=np.arange(sum(len(q) for q in slots)) < len(slots[0]),
        poles=np.concatenate(poles) if poles else np.zeros((0, 2)), material=material)


def _kerb_slots(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Kerbside parking slots on the straight parts of every grid edge, both sides."""
    out = []
    for axis in (0, 1):
        lines, cross = (xs, ys) if axis == 0 else (ys, xs)
        for k, c in enumerate(lines):
            for a, b in itertools.pairwise(cross):
                lo = a + (CORNER_RADIUS_M + 12.0 if (k in (0, GRID - 1) and a == cross[0]) else 20.0)
                hi = b - (CORNER_RADIUS_M + 12.0 if (k in (0, GRID - 1) and b == cross[-1]) else 20.0)
                along = np.arange(lo, hi, 6.5)
                for side in (-1.0, 1.0):
                    pos = c + side * PARKING_OFFSET_M
                    if axis == 0:  # north–south line at x = c; traffic on the east side goes north
                        yaw = np.pi / 2 if side > 0 else -np.pi / 2
                        out.append(np.stack([np.full_like(along, pos), along,
                                             np.full_like(along, yaw)], 1))
                    else:
                        yaw = 0.0 if side < 0 else np.pi
                        out.append(np.stack([along, np.full_like(along, pos),
                                             np.full_like(along, yaw)], 1))
    return np.concatenate(out)


def _lot_slots(lot: Polygon) -> np.ndarray:
    """Perpendicular parking slots (2.7 m × 5.5 m) in rows with 7 m aisles inside `lot`."""
    x0, y0, x1, y1 = lot.bounds
    out = []
    for row, y in enumerate(np.arange(y0 + 3.0, y1 - 3.0, 9.0)):
        xsl = np.arange(x0 + 1.5, x1 - 1.5, 2.7)
        yaw = np.pi / 2 if row % 2 == 0 else -np.pi / 2
        out += [(x, y, yaw) for x in xsl]
    out = np.asarray(out, dtype=np.float64).reshape(-1, 3)
    if len(out) == 0:
        return out
    rects = shapely.polygons(bev_corners(out[:, 0], out[:, 1], 2.2, 5.0, out[:, 2]))
    return out[shapely.contains(lot, rects)]


def _buildings_along(zone: Polygon, rng: np.random.Generator) -> np.ndarray:
    """Row buildings facing the street along the zone's exterior (ccw: inside on the left)."""
    ring = np.asarray(orient(zone.geoms[0] if hasattr(zone, "geoms") else zone, 1.0).exterior.coords)
    seg = np.diff(ring, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    placed: list[Polygon] = []
    out = []
    s = rng.uniform(0.0, 8.0)
    while s < cum[-1] - 10.0:
        length, depth, height = rng.uniform(12, 30), rng.uniform(10, 22), rng.uniform(5, 25)
        k = min(np.searchsorted(cum, s + length / 2) - 1, len(seg) - 1)
        t = seg[k] / max(np.hypot(*seg[k]), 1e-9)
        p = np.array([np.interp(s + length / 2, cum, ring[:, 0]),
                      np.interp(s + length / 2, cum, ring[:, 1])])
        centre = p + np.array([-t[1], t[0]]) * (depth / 2 + 0.5)
        yaw = float(np.arctan2(t[1], t[0]))
        poly = Polygon(bev_corners(centre[0], centre[1], depth, length, yaw)[0])
        if zone.contains(poly) and not any(poly.buffer(1.0).intersects(q) for q in placed):
            placed.append(poly)
            out.append((centre[0], centre[1], length, depth, yaw, height))
        s += length + rng.uniform(2.0, 9.0)
    return np.asarray(out, dtype=np.float64).reshape(-1, 6)


def _resample(ring: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.diff(ring, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    s = np.arange(0.0, cum[-1], spacing)
    return np.stack([np.interp(s, cum, ring[:, 0]), np.interp(s, cum, ring[:, 1])], 1)


def _fill(img: np.ndarray, geom, value: int, res: float, flip: bool) -> None:
    """Rasterise a shapely (Multi)Polygon into `img` (holes cleared back to 0)."""
    h = img.shape[0]

    def px(coords):
        c = np.asarray(coords)[:, :2] / res
        if flip:
            c[:, 1] = h - c[:, 1]
        return np.round(c).astype(np.int32)

    for poly in shapely.get_parts(geom):
        cv2.fillPoly(img, [px(poly.exterior.coords)], int(value))
        for hole in poly.interiors:
            cv2.fillPoly(img, [px(hole.coords)], 0)


def _material_raster(extent: float, road, blocks) -> np.ndarray:
    n = int(np.ceil(extent / MATERIAL_RES_M))
    img = np.zeros((n, n), np.uint8)
    for blk in blocks:
        walk = blk.buffer(-SIDEWALK_INNER_M).difference(blk.buffer(-SIDEWALK_OUTER_M))
        _fill(img, walk, SIDEWALK, MATERIAL_RES_M, flip=False)
    # parking strips (between lanes and sidewalk) count as road surface
    for blk in blocks:
        _fill(img, blk.difference(blk.buffer(-SIDEWALK_INNER_M)), ROAD, MATERIAL_RES_M, flip=False)
    return img


def map_mask_png(world: World) -> bytes:
    """The devkit 'semantic_prior' map: drivable area = 255 on a 0.1 m grid, row 0 = north."""
    n = int(np.ceil(world.extent_m / MAP_RES_M))
    img = np.zeros((n, n), np.uint8)
    _fill(img, world.road, 255, MAP_RES_M, flip=True)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    return buf.tobytes()


def static_mesh(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground quad, buildings and poles → (V, 3) float32 vertices, (F, 3) uint32 faces,
    (F,) uint8 kind per face (0 ground, 1 building, 2 pole)."""
    e, m = world.extent_m, 300.0
    gv = np.array([[-m, -m, 0], [e + m, -m, 0], [e + m, e + m, 0], [-m, e + m, 0]], np.float64)
    gf = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    b = world.buildings
    bv, bf = box_mesh(b[:, 0], b[:, 1], np.zeros(len(b)), b[:, 2], b[:, 3], b[:, 5], b[:, 4])
    p = world.poles
    pv, pf = box_mesh(p[:, 0], p[:, 1], np.zeros(len(p)), 0.3, 0.3, 4.0, np.zeros(len(p)))
    verts = np.concatenate([gv, bv, pv]).astype(np.float32)
    faces = np.concatenate([gf, bf + len(gv), pf + len(gv) + len(bv)]).astype(np.uint32)
    kind = np.concatenate([np.zeros(len(gf)), np.ones(len(bf)), np.full(len(pf), 2)]).astype(np.uint8)
    return verts, faces, kind


UNIT_BOX = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0.0, 1.0)])
_UNIT_V = UNIT_BOX  # box_mesh's unit box: x, y ∈ ±0.5, z ∈ {0, 1}
_UNIT_F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                    [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
BOX_TRIS = len(_UNIT_F)


def box_mesh(x, y, z0, length, width, height, yaw) -> tuple[np.ndarray, np.ndarray]:
    """N boxes (bottom at z0) → (8N, 3) vertices, (12N, 3) faces; box i owns faces 12i … 12i+11."""
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    n = len(x)
    y, z0, length, width, height, yaw = (
        np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)) for a in (y, z0, length, width, height, yaw))
    local = _UNIT_V[None] * np.stack([length, width, height], 1)[:, None]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    v = np.stack([x[:, None] + local[..., 0] * c - local[..., 1] * s,
                  y[:, None] + local[..., 0] * s + local[..., 1] * c,
                  z0[:, None] + local[..., 2]], -1).reshape(-1, 3)
    f = (_UNIT_F[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    return v, f
