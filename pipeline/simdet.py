"""A simulated ("noisy ground truth") detector for controlled studies before a learned one exists.

For every ground-truth object of an fd class at a keyframe (gt_tracks + the step-0 gt_boxes):

- detected with probability `p_max` · range term · points term, where the range term is
  1 / (1 + exp((d − range_half_m) / range_width_m)) (d = BEV distance to the ego vehicle, and 0
  beyond `max_range_m`) and the points term is 1 − exp(−num_lidar_pts / points_scale) (objects
  without LiDAR points are never detected);
- a detection carries Gaussian noise: centre σ = pos_sigma_m + pos_sigma_per_m · d (x, y) and
  z_sigma_m (z), size × exp(N(0, size_sigma_frac)), yaw σ = yaw_sigma_rad, velocity σ =
  vel_sigma_mps + vel_sigma_frac · |v| per axis around the object's velocity `v`;
- `v` (`velocity`): `past` (default) is the backward difference of the ground-truth centre,
  (position now − position at the scene's previous keyframe) / their real time apart, 0 where
  the object is not annotated there — what a detector that sees only the current and past
  sweeps can know; `central` is the devkit's box velocity (previous and next annotation, a NULL
  one counting as zero), which looks half a second into the future;
- its score grows with its quality: 0.2 + 0.7 · q · p_detect + N(0, score_noise), clipped to
  [0.01, 0.99], where q = exp(−½ (centre error / quality_scale_m)²).

False positives: Poisson(fp_<class>_per_sample) per sample and class, uniform over the disc of
radius `max_range_m` around the ego vehicle, class-mean size, uniform yaw, velocity N(0,
fp_vel_sigma_mps), score 0.05 + 0.4 · Beta(2, 5).

The output is a `detections` table (method `simdet` by default) with one extra column at the end,
`source_instance_token` (the GT instance a detection was made from; NULL for a false positive).
`detection_id` is the rank by descending score within the sample. Everything is drawn from one
`numpy` generator seeded with `seed` after sorting the input, so the output is deterministic.
Results made from it are simulated: its config JSON says so (`simulated: true`).
"""

from __future__ import annotations

import dataclasses
import enum
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.classes import CLASSES, PerClass
from pipeline.errors import FdInputError
from pipeline.io import write_json_atomic, write_parquet_atomic
from pipeline.methods import Provenance
from pipeline.schemas import (
    DETECTIONS,
    ObjectClass,
    check_method_name,
    validate,
    with_covered_samples,
)
from pipeline.workspace import Workspace

SIMULATED_NOTE = ("simulated detections: noisy copies of the ground truth made by "
                  "`fd detect --simulated` (pipeline/simdet.py), not the output of a detector")

# class-mean box size (w, l, h) in metres, for false positives
_MEAN_SIZE = {ObjectClass.CAR.value: (1.95, 4.6, 1.73),
              ObjectClass.PEDESTRIAN.value: (0.67, 0.73, 1.77)}


class SimVelocity(str, enum.Enum):
    """Which ground-truth velocity the simulated detections are noisy copies of (module doc)."""

    PAST = "past"
    CENTRAL = "central"


@dataclasses.dataclass(frozen=True)
class SimDetConfig:
    """Parameters of the simulated detector (units in the names)."""

    method: str = "simdet"
    seed: int = 0
    p_max: float = 0.97
    max_range_m: float = 60.0
    range_half_m: float = 55.0
    range_width_m: float = 6.0
    points_scale: float = 3.0
    pos_sigma_m: float = 0.10
    pos_sigma_per_m: float = 0.004
    z_sigma_m: float = 0.10
    size_sigma_frac: float = 0.05
    yaw_sigma_rad: float = 0.05
    vel_sigma_mps: float = 0.10
    vel_sigma_frac: float = 0.10
    quality_scale_m: float = 0.5
    score_noise: float = 0.05
    # false positives per sample, per class (`fp_per_sample.car` in method_settings)
    fp_per_sample: PerClass = dataclasses.field(
        default_factory=lambda: PerClass(car=2.0, pedestrian=1.0))
    fp_vel_sigma_mps: float = 0.5
    velocity: SimVelocity = SimVelocity.PAST

    def __post_init__(self) -> None:
        check_method_name(self.method)
        try:
            object.__setattr__(self, "velocity", SimVelocity(self.velocity))
        except ValueError:
            raise FdInputError(f"unknown simulated velocity {self.velocity!r} (known: "
                               + ", ".join(v.value for v in SimVelocity) + ")") from None
        if not 0.0 <= self.p_max <= 1.0:
            raise FdInputError(f"p_max must be in [0, 1], got {self.p_max}")
        for name in ("max_range_m", "range_width_m", "points_scale", "quality_scale_m"):
            if getattr(self, name) <= 0:
                raise FdInputError(f"{name} must be > 0, got {getattr(self, name)}")
        if min(self.fp_per_sample.values(CLASSES)) < 0:
            raise FdInputError(f"fp_per_sample must be ≥ 0, got {self.fp_per_sample}")
        for name in ("pos_sigma_m", "vel_sigma_mps", "vel_sigma_frac", "size_sigma_frac", "yaw_sigma_rad", "score_noise"):
            if getattr(self, name) < 0:
                raise FdInputError(f"{name} must be ≥ 0, got {getattr(self, name)}")


def detection_probability(dist_m: np.ndarray, num_pts: np.ndarray,
                          config: SimDetConfig) -> np.ndarray:
    """(N,) BEV range (m) and LiDAR point counts → (N,) probability of being detected."""
    d = np.asarray(dist_m, dtype=np.float64)
    pts = np.asarray(num_pts, dtype=np.float64)
    range_term = 1.0 / (1.0 + np.exp((d - config.range_half_m) / config.range_width_m))
    range_term = np.where(d <= config.max_range_m, range_term, 0.0)
    points_term = 1.0 - np.exp(-np.maximum(pts, 0.0) / config.points_scale)
    return config.p_max * range_term * points_term


def _f(table: pa.Table, name: str) -> np.ndarray:
    return np.nan_to_num(table.column(name).to_numpy(zero_copy_only=False).astype(np.float64))


def past_velocity(samples: pa.Table, tracks: pa.Table, boxes: pa.Table, b: pa.Table
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(vx, vy) (N,) m/s of the N `tracks` rows (their step-0 boxes `b`): the backward difference
    to the same instance's step-0 box at the previous keyframe (samples.prev_token) over the
    real time apart; 0 where there is none. `boxes`: step-0 gt_boxes."""
    prev_of = pc.index_in(tracks.column("sample_token"),
                          value_set=samples.column("sample_token").combine_chunks())
    prev_tok = pc.take(samples.column("prev_token").combine_chunks(), prev_of)
    key = pc.binary_join_element_wise(pc.fill_null(prev_tok, ""), tracks.column("instance_token"),
                                      "/")
    all_keys = pc.binary_join_element_wise(boxes.column("sample_token"),
                                           boxes.column("instance_token"), "/").combine_chunks()
    pos = pc.index_in(key, value_set=all_keys)
    ok = pos.is_valid().to_numpy(zero_copy_only=False)
    p = boxes.take(pc.fill_null(pos, 0))
    dt = (b.column("timestamp_us").to_numpy().astype(np.float64)
          - p.column("timestamp_us").to_numpy().astype(np.float64)) / 1e6
    ok &= dt > 0
    safe = np.where(ok, dt, 1.0)
    vx = np.where(ok, (_f(b, "x_m") - _f(p, "x_m")) / safe, 0.0)
    vy = np.where(ok, (_f(b, "y_m") - _f(p, "y_m")) / safe, 0.0)
    return vx, vy


def simulate_detections(samples: pa.Table, gt_tracks: pa.Table, gt_boxes: pa.Table,
                        config: SimDetConfig = SimDetConfig()) -> pa.Table:
    """Ground truth of the given samples → a DETECTIONS table (+ `source_instance_token`)."""
    rng = np.random.default_rng(config.seed)
    classes = [c.value for c in ObjectClass]
    sample_set = samples.column("sample_token").combine_chunks()
    tracks = gt_tracks.filter(pc.and_(pc.is_in(gt_tracks.column("class"), pa.array(classes)),
                                      pc.is_in(gt_tracks.column("sample_token"), sample_set)))
    tracks = tracks.sort_by([("sample_token", "ascending"), ("instance_token", "ascending")])
    boxes = gt_boxes.filter(pc.equal(gt_boxes.column("step"), 0))
    key = lambda t: pc.binary_join_element_wise(t.column("sample_token"),
                                                 t.column("instance_token"), "/")
    idx = pc.index_in(key(tracks), value_set=key(boxes).combine_chunks())
    if idx.null_count:
        raise FdInputError(f"gt_boxes lack the step-0 box of {idx.null_count} gt_tracks row(s)")
    b = boxes.take(idx)
    n = tracks.num_rows

    dist = _f(tracks, "ego_dist_m")
    p = detection_probability(dist, _f(tracks, "num_lidar_pts"), config)
    hit = rng.random(n) < p
    sigma = config.pos_sigma_m + config.pos_sigma_per_m * dist
    ex, ey = rng.normal(0, 1, n) * sigma, rng.normal(0, 1, n) * sigma
    size_noise = np.exp(rng.normal(0, config.size_sigma_frac, (n, 3)))
    gvx, gvy = (_f(b, "vx_mps"), _f(b, "vy_mps")) if config.velocity is SimVelocity.CENTRAL \
        else past_velocity(samples, tracks, boxes, b)
    vsig = config.vel_sigma_mps + config.vel_sigma_frac * np.hypot(gvx, gvy)
    tp = {
        "x_m": _f(b, "x_m") + ex, "y_m": _f(b, "y_m") + ey,
        "z_m": _f(b, "z_m") + rng.normal(0, config.z_sigma_m, n),
        "w_m": _f(b, "w_m") * size_noise[:, 0], "l_m": _f(b, "l_m") * size_noise[:, 1],
        "h_m": _f(b, "h_m") * size_noise[:, 2],
        "yaw_rad": _f(b, "yaw_rad") + rng.normal(0, config.yaw_sigma_rad, n),
        "vx_mps": gvx + rng.normal(0, 1, n) * vsig,
        "vy_mps": gvy + rng.normal(0, 1, n) * vsig,
    }
    quality = np.exp(-0.5 * (np.hypot(ex, ey) / config.quality_scale_m) ** 2)
    tp_score = 0.2 + 0.7 * quality * p + rng.normal(0, config.score_noise, n)
    keep = np.nonzero(hit)[0]

    # false positives, per sample and class
    s = samples.sort_by("sample_token")
    s_tok = np.asarray(s.column("sample_token").to_pylist(), dtype=object)
    ego_x, ego_y, ego_z = _f(s, "ego_x_m"), _f(s, "ego_y_m"), _f(s, "ego_z_m")
    fp_parts = []
    for cls, rate in ((c, config.fp_per_sample.of(c)) for c in CLASSES):
        counts = rng.poisson(rate, len(s_tok))
        si = np.repeat(np.arange(len(s_tok)), counts)
        m = len(si)
        r = config.max_range_m * np.sqrt(rng.random(m))
        th = rng.uniform(-np.pi, np.pi, m)
        w, l, h = _MEAN_SIZE[cls]
        fp_parts.append({
            "sample_token": s_tok[si], "class": np.full(m, cls, dtype=object),
            "x_m": ego_x[si] + r * np.cos(th), "y_m": ego_y[si] + r * np.sin(th),
            "z_m": ego_z[si], "w_m": np.full(m, w), "l_m": np.full(m, l), "h_m": np.full(m, h),
            "yaw_rad": rng.uniform(-np.pi, np.pi, m),
            "vx_mps": rng.normal(0, config.fp_vel_sigma_mps, m),
            "vy_mps": rng.normal(0, config.fp_vel_sigma_mps, m),
            "score": 0.05 + 0.4 * rng.beta(2.0, 5.0, m),
            "source_instance_token": np.full(m, None, dtype=object),
        })

    cols = {
        "sample_token": np.asarray(tracks.column("sample_token").to_pylist(), dtype=object)[keep],
        "class": np.asarray(tracks.column("class").to_pylist(), dtype=object)[keep],
        **{k: v[keep] for k, v in tp.items()},
        "score": np.clip(tp_score[keep], 0.01, 0.99),
        "source_instance_token":
            np.asarray(tracks.column("instance_token").to_pylist(), dtype=object)[keep],
    }
    allc = {k: np.concatenate([cols[k]] + [fp[k] for fp in fp_parts]) for k in cols}
    allc["yaw_rad"] = (allc["yaw_rad"] + np.pi) % (2 * np.pi) - np.pi

    # detection_id = rank by descending score within the sample
    order = np.lexsort((-allc["score"], allc["sample_token"].astype(str)))
    allc = {k: v[order] for k, v in allc.items()}
    tok = allc["sample_token"].astype(str)
    total = len(tok)
    first = np.r_[0, np.nonzero(tok[1:] != tok[:-1])[0] + 1] if total else np.zeros(0, int)
    start = np.repeat(first, np.diff(np.r_[first, total]))
    det_id = np.arange(total) - start

    arrays = {
        "method": pa.array(np.full(total, config.method, dtype=object).tolist(), pa.string()),
        "sample_token": pa.array(allc["sample_token"].tolist(), pa.string()),
        "detection_id": pa.array(det_id.astype(np.int64)),
        "class": pa.array(allc["class"].tolist(), pa.string()),
        **{k: pa.array(allc[k].astype(np.float64)) for k in
           ("x_m", "y_m", "z_m", "w_m", "l_m", "h_m", "yaw_rad", "vx_mps", "vy_mps", "score")},
    }
    table = pa.table({k: arrays[k] for k in DETECTIONS.names}).cast(DETECTIONS)
    return table.append_column("source_instance_token",
                               pa.array(allc["source_instance_token"].tolist(), pa.string()))


def write_simdet(workspace: Path, out: Path | None = None, split: str | None = None,
                 config: SimDetConfig = SimDetConfig(),
                 provenance: Provenance | None = None) -> tuple[Path, pa.Table]:
    """Run the simulated detector on W (optionally one split); write W/detections/<method>.parquet
    (or `out`) and its config JSON (<out stem>.json, with `simulated: true`) beside it. The
    table is validated (`schemas.validate`) and covers every sample it ran on
    (`schemas.COVERED_KEY`), detections there or not. Records its methods row (simulated)
    as `provenance` says (`pipeline.methods`)."""
    ws = Workspace(Path(workspace))
    ws.require_dataset()
    record = (provenance or Provenance()).recorder(ws.root)
    samples = ws.read("samples")
    if split is not None:
        splits = set(samples.column("split").to_pylist())
        if split not in splits:
            raise FdInputError(f"split {split!r} not in the workspace (has: "
                               + ", ".join(sorted(map(str, splits))) + ")")
        samples = samples.filter(pc.equal(samples.column("split"), split))
    det = simulate_detections(samples, ws.read("gt_tracks"), ws.read("gt_boxes"), config)
    det = with_covered_samples(validate(det, DETECTIONS, "detections"),
                               samples.column("sample_token").to_pylist())
    out = Path(out) if out is not None else ws.root / "detections" / f"{config.method}.parquet"
    write_parquet_atomic(det, out)
    write_json_atomic({"command": "detect --simulated", "simulated": True, "note": SIMULATED_NOTE,
                       "workspace": str(ws.root), "split": split, "config": config},
                      out.with_suffix(".json"))
    record([config.method], producer="detect --simulated", kind="detections", output=out,
           config=config, simulated=True)
    return out, det
