"""Typed, frozen configuration of the learned models (detector, FutureDet, FaF*).

One `Config` per method (`make_config(method, preset)`); command-line overrides
`section.field=value` (or a bare `field=value` when the name is unique) are parsed into the
dataclass field's own type by `apply_overrides` (`pipeline.settings`). A run records its
config as `config_to_json` (with `CONFIG_VERSION`); `config_from_json` reads any recorded
version through `migrate_config` and rejects unknown keys. After training only
`INFERENCE_KEYS` may change (`apply_inference_overrides`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any

from futuredet.choices import (  # re-exported: `from futuredet.config import Method` stays
    _V0_MISSING,
    _V1_ADDED,
    _V2_ADDED,
    _V3_ADDED,
    CONFIG_VERSION,
    INFERENCE_KEYS,
    RECURRENCE_KEYS,  # noqa: F401 (re-exported)
    CvHypothesis,
    Encoder,
    MemoryFormat,
    Method,
    PasteLevel,
    Precision,
    Preset,
    RankMode,
    WarpCarry,
    is_inference_key,
)
from pipeline import settings
from pipeline.classes import CLASSES, PerClass
from pipeline.errors import FdInputError
from pipeline.io import to_jsonable
from pipeline.schemas import KEYFRAME_STEP_S, NUM_STEPS, ObjectClass


@dataclass(frozen=True)
class GridConfig:
    """The BEV grid in the keyframe LiDAR frame (metres)."""

    x_min_m: float = -51.2
    x_max_m: float = 51.2
    y_min_m: float = -51.2
    y_max_m: float = 51.2
    z_min_m: float = -5.0
    z_max_m: float = 3.0
    pillar_m: float = 0.4

    @property
    def nx(self) -> int:
        return round((self.x_max_m - self.x_min_m) / self.pillar_m)

    @property
    def ny(self) -> int:
        return round((self.y_max_m - self.y_min_m) / self.pillar_m)


@dataclass(frozen=True)
class ModelConfig:
    """PointPillars encoder, BEV backbone/neck and CenterPoint heads."""

    pfn_channels: tuple[int, ...] = (32,)
    time_bins: int = 5  # per-pillar point counts per lag bin as extra BEV channels (0: none)
    time_bin_s: float = 0.1  # width of a lag bin (s)
    time_min_z_m: float = -1.4  # lag-bin counts use points above this height (LiDAR frame;
    # the sensor is ≈ 1.8 m above the road on nuScenes and the simulated car)
    # correlation of the newest and oldest lag bins over shifts −r … r pillars in steps of
    # corr_step (0: off): motion as an input channel, for schedules too short to learn it
    corr_step: int = 0
    corr_radius: int = 16
    layer_nums: tuple[int, ...] = (1, 2, 2)  # extra 3×3 convs per backbone block
    layer_strides: tuple[int, ...] = (2, 2, 2)  # stride of each block w.r.t. the previous one
    layer_channels: tuple[int, ...] = (32, 64, 128)
    up_channels: tuple[int, ...] = (64, 64, 64)  # each block resampled to out_stride
    out_stride: int = 2  # head resolution w.r.t. the pillar grid
    head_channels: int = 64  # shared head conv
    head_conv_channels: int = 32  # per (step, class) head conv
    recurrent: bool = True  # FutureDet: step i's head sees a transform of step i−1's features
    recurrent_channels: int = 32
    recurrent_dilation: int = 1  # > 1: the recurrent block adds a conv of this dilation
    # kernel of step i's conv over [shared features, step i−1's (warped) recurrent block]: 1
    # mixes channels only (the warp moves the features, the per-step head conv after it is
    # 3 × 3) at 1/9 of the FLOPs (docs/results/training_speed.md: faster, less accurate)
    step_kernel: int = 3
    # > 0 (FutureDet): motion-warped recurrence. A 1×1 conv on step i−1's recurrent block
    # predicts this many per-cell displacement modes to step i (residuals on constant velocity,
    # with mode logits) and the block's output is forward-splatted along them before step i's
    # conv. 0: the paper's conv-only block, which shifts features ±1 cell per step.
    warp_modes: int = 2
    warp_max_code: float = 4.0  # |displacement| clamp, vel_scale_mps · step_dt_s units
    warp_carry: WarpCarry = WarpCarry.STRONGEST
    encoder: Encoder = Encoder.PILLARS
    voxel_z_m: float = 1.0  # voxel height (BEV size: grid.pillar_m); z range / this is an integer
    voxel_channels: tuple[int, ...] = (16, 32)  # Conv3d stack, each halving the height bins
    map_channel: bool = False  # the drivable-area mask as a BEV input channel (`futuredet.maps`)


@dataclass(frozen=True)
class DataConfig:
    classes: tuple[ObjectClass, ...] = (ObjectClass.CAR, ObjectClass.PEDESTRIAN)
    nsweeps: int = 10  # keyframe included
    allow_missing_sweeps: bool = False  # proceed with the sweeps whose files exist
    point_cache: bool = True  # accumulated sweeps cached in W/.fd-cache (`futuredet.pointcache`)
    train_split: str = "train"
    val_split: str = "val"
    min_lidar_pts: int = 1  # training targets need at least this many points at step 0
    remove_close_m: float = 1.0  # drop returns off the ego vehicle itself
    augment: bool = True
    flip: bool = True
    rot_range_rad: float = math.pi / 8
    scale_min: float = 0.95
    scale_max: float = 1.05
    step_dt_s: float = KEYFRAME_STEP_S  # time between the steps (keyframes, 2 Hz)
    copy_paste: bool = True  # trajectory copy-paste (only when augment is on)
    paste_static: int = 2  # per-frame caps by motion subclass (the reference's values)
    paste_linear: int = 4
    paste_nonlinear: int = 6
    paste_min_pts: int = 5  # database entries need this many LiDAR points at step 0
    paste_rotate: bool = True  # rotate pasted trajectories about the sensor (whole future)
    paste_level: PasteLevel = PasteLevel.TRAJECTORY


@dataclass(frozen=True)
class TargetConfig:
    min_radius: int = 2  # heatmap Gaussian radius floor (output cells)
    min_overlap: float = 0.1
    max_objects: int = 128  # per frame, step and class
    speed_radius: bool = True  # FutureDet: radius × min(max(1, |v|·(i+1)/2), 4)
    hm_weight: float = 1.0
    # FutureDet: weight of step 0's losses against each future step's (total normalised by the
    # weight sum). 1 = every step alike; the CPU preset gives step 0 — the current detection and
    # the velocity every forecast starts from — as much weight as the six futures together
    step0_weight: float = 6.0
    loc_weight: float = 0.25
    vel_code_weight: float = 2.0  # per vel_scale_mps unit (1.0 = CenterPoint's 0.2 per m/s)
    vel_scale_mps: float = 5.0  # velocities (and FaF* steps) are regressed in these units
    vel_huber_beta: float = 1.0  # Huber loss on velocity codes below this error (0: plain L1)
    dense_vel_radius: int = 2  # > 0: supervise velocity on every cell within this many output
    # cells of a centre (nearest centre wins), not at the centre cell only
    traj_code_weight: float = 0.5  # per vel_scale_mps unit: 0.2 per metre of a 0.5 s step
    warp_weight: float = 0.5  # displacement-mode loss of the warped recurrence (per code unit)
    warp_radius: int = 2  # displacement targets on cells within this many cells of a centre
    warp_bg_weight: float = 0.02  # other cells of step 0: every mode pulled towards 0
    warp_mode_weight: float = 0.5  # cross-entropy of the mode logits (winner-takes-all label)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 5  # CPU preset: FutureDet ≈ 37 min on 2 cores on the default `fd synth` world
    batch_size: int = 2
    lr_max: float = 2e-3  # CPU preset; the nuscenes preset uses the reference's 1e-3
    weight_decay: float = 0.01
    pct_start: float = 0.4
    div_factor: float = 10.0
    grad_clip: float = 35.0
    seed: int = 0
    precision: Precision = Precision.AUTO
    memory_format: MemoryFormat = MemoryFormat.AUTO
    # torch.compile (inductor) the backbone and head convolutions for training; needs a C++
    # compiler (without one: a warning, then eager). Off: slower on 2-core AVX2 CPUs
    compile: bool = False
    # DataLoader worker processes. 0 on the 2-core CPU preset: with the point cache a sample
    # loads in ~30 ms, and a worker process would take that core from the compute threads
    num_workers: int = 0
    log_every: int = 5
    validate: bool = True  # evaluate AP_det on the val split after every epoch
    val_max_samples: int = 0  # 0 = the whole val split


@dataclass(frozen=True)
class DecodeConfig:
    score_threshold: float = 0.1  # step-0 (current) detections
    future_score_threshold: float = 0.1  # FutureDet's steps 1 … 6
    max_per_class: int = 100  # per frame, step and class
    nms_kernel: int = 3  # local-maximum window (output cells)
    rank: RankMode = RankMode.LAST
    max_hypotheses: int = 0  # FutureDet hypotheses kept per current detection (0 = all)
    # backcast association gates (m), per class
    gate_m: PerClass = field(default_factory=lambda: PerClass(car=2.0, pedestrian=1.0))
    cv_hypothesis: CvHypothesis = CvHypothesis.ALWAYS
    # with `always`: a detection whose best chain scores below this is forecast at constant
    # velocity first (0 = chains always first)
    cv_first_below: float = 0.2
    # FutureDet with the warped recurrence: this many warp-mode rollouts per detection (the
    # most probable paths along its own displacement modes, `futuredet.rollout`), ranked after
    # its chains and constant-velocity future (0 = none)
    mode_beam: int = 5


@dataclass(frozen=True)
class Config:
    method: Method = Method.DETECTOR
    preset: Preset = Preset.CPU
    grid: GridConfig = field(default_factory=GridConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)

    @property
    def num_steps(self) -> int:
        """Steps with their own detection heads (t only, or t … t+6 for FutureDet)."""
        return NUM_STEPS if self.method is Method.FUTUREDET else 1

    @property
    def out_cell_m(self) -> float:
        return self.grid.pillar_m * self.model.out_stride

    @property
    def out_shape(self) -> tuple[int, int]:
        """(H, W) of the head outputs (rows = y, columns = x)."""
        return self.grid.ny // self.model.out_stride, self.grid.nx // self.model.out_stride

    def validate(self) -> Config:
        g, m = self.grid, self.model
        if g.nx <= 0 or g.ny <= 0:
            raise FdInputError("grid: empty range")
        total = m.out_stride
        strides = 1
        for s in m.layer_strides:
            strides *= s
        if g.nx % strides or g.ny % strides or g.nx % total or g.ny % total:
            raise FdInputError(f"grid {g.nx}×{g.ny} is not divisible by the backbone strides")
        if not (len(m.layer_nums) == len(m.layer_strides) == len(m.layer_channels)
                == len(m.up_channels)):
            raise FdInputError("model: layer_nums, layer_strides, layer_channels and up_channels "
                               "must have the same length")
        if m.time_bins < 0 or m.corr_step < 0 or m.corr_radius < 0:
            raise FdInputError("model.time_bins, corr_step and corr_radius must be ≥ 0")
        if m.corr_step > 0 and m.time_bins < 2:
            raise FdInputError("model.corr_step > 0 needs model.time_bins ≥ 2 (it correlates "
                               "the newest and the oldest lag bin)")
        nz = (g.z_max_m - g.z_min_m) / m.voxel_z_m if m.voxel_z_m > 0 else 0.0
        if nz < 1 or abs(nz - round(nz)) > 1e-6 or not m.voxel_channels \
                or min(m.voxel_channels) < 1:
            raise FdInputError("model.voxel_z_m must divide grid.z_max_m − grid.z_min_m into "
                               "≥ 1 bins and model.voxel_channels be ≥ 1 each")
        if m.recurrent_dilation < 1:
            raise FdInputError("model.recurrent_dilation must be ≥ 1")
        if m.step_kernel < 1 or m.step_kernel % 2 == 0:
            raise FdInputError(f"model.step_kernel must be an odd kernel size ≥ 1, got "
                               f"{m.step_kernel}")
        if m.warp_modes < 0 or m.warp_max_code <= 0:
            raise FdInputError("model.warp_modes must be ≥ 0 and model.warp_max_code > 0")
        if self.target.step0_weight <= 0:
            raise FdInputError("target.step0_weight must be > 0")
        if self.target.warp_radius < 0:
            raise FdInputError("target.warp_radius must be ≥ 0")
        if self.target.vel_scale_mps <= 0:
            raise FdInputError("target.vel_scale_mps must be > 0")
        d = self.decode
        if not (0 <= d.score_threshold < 1 and 0 <= d.future_score_threshold < 1):
            raise FdInputError("decode.score_threshold and decode.future_score_threshold must "
                               "be in [0, 1)")
        if not 0 <= d.cv_first_below <= 1:
            raise FdInputError("decode.cv_first_below must be in [0, 1]")
        if d.mode_beam < 0:
            raise FdInputError("decode.mode_beam must be ≥ 0")
        if min(d.gate_m.values(CLASSES)) <= 0:
            raise FdInputError("decode.gate_m.car and decode.gate_m.pedestrian must be > 0")
        if self.data.nsweeps < 1:
            raise FdInputError("data.nsweeps must be ≥ 1")
        if not self.data.classes:
            raise FdInputError("data.classes is empty")
        self._validate_train()
        return self

    def _validate_train(self) -> None:
        """Bounds of the training loop's settings (each bound named in its message)."""
        t = self.train
        bounds = [("epochs", t.epochs, 1, 10_000), ("batch_size", t.batch_size, 1, 256),
                  ("num_workers", t.num_workers, 0, 64), ("log_every", t.log_every, 1, 10**9),
                  ("val_max_samples", t.val_max_samples, 0, 10**9),
                  ("seed", t.seed, 0, 2**32 - 1)]
        for name, value, lo, hi in bounds:
            if not lo <= value <= hi:
                raise FdInputError(f"train.{name} must be in {lo}..{hi}, got {value}")
        positive = [("lr_max", t.lr_max), ("div_factor", t.div_factor),
                    ("grad_clip", t.grad_clip)]
        for name, value in positive:
            if not (math.isfinite(value) and value > 0):
                raise FdInputError(f"train.{name} must be a finite number > 0, got {value}")
        if not (math.isfinite(t.weight_decay) and t.weight_decay >= 0):
            raise FdInputError(f"train.weight_decay must be finite and ≥ 0, got {t.weight_decay}")
        if not 0 < t.pct_start < 1:
            raise FdInputError(f"train.pct_start must be in (0, 1), got {t.pct_start}")


def make_config(method: Method = Method.DETECTOR, preset: Preset = Preset.CPU) -> Config:
    """The default configuration of `method` at `preset` scale."""
    method, preset = Method(method), Preset(preset)
    cfg = Config(method=method, preset=preset)
    if preset is Preset.NUSCENES:
        cfg = replace(
            cfg,
            grid=replace(cfg.grid, pillar_m=0.2),
            model=replace(cfg.model, pfn_channels=(64, 64), layer_nums=(3, 5, 5),
                          layer_channels=(64, 128, 256), up_channels=(128, 128, 128),
                          out_stride=4, head_channels=64, head_conv_channels=64,
                          recurrent_channels=64, time_bins=0,  # the paper's inputs
                          warp_modes=0),  # and its conv-only recurrence
            data=replace(cfg.data, nsweeps=10),
            target=replace(cfg.target, vel_code_weight=1.0, vel_huber_beta=0.0,
                           dense_vel_radius=0, step0_weight=1.0),
            train=replace(cfg.train, epochs=20, batch_size=4, num_workers=4, lr_max=1e-3),
        )
    return cfg.validate()


# --- overrides ------------------------------------------------------------------------------

_FIXED = ("method", "preset")  # chosen by make_config, not by key=value overrides


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """Apply `key=value` overrides; key is `section.field` or a field name unique across
    sections (`lr_max=3e-4`). Raises FdInputError on unknown keys or unparsable values."""
    return settings.apply_overrides(cfg, overrides, fixed=_FIXED).validate()


def apply_inference_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """`apply_overrides` on a trained run's config, for `INFERENCE_KEYS` only: any other key
    is an FdInputError naming it (the trained network depends on it)."""
    overrides = list(overrides)
    for item in overrides:
        key, _ = settings.split_override(item)
        path = settings.resolve_key(Config, key, fixed=_FIXED)
        if not is_inference_key(path):
            raise FdInputError(f"fd infer --set {key}: the trained network depends on {path}; "
                               f"after training only {', '.join(INFERENCE_KEYS)} may be set")
    return apply_overrides(cfg, overrides)


# --- run records ----------------------------------------------------------------------------

def config_to_json(cfg: Config) -> dict[str, Any]:
    """The run record of `cfg`: `to_jsonable(cfg)` with its `config_version`."""
    return {"config_version": CONFIG_VERSION, **to_jsonable(cfg)}


def migrate_config(record: dict[str, Any]) -> dict[str, Any]:
    """A run's config record of any version → the current layout, without config_version.

    Versions 0 … 4: `decode.gate_car_m` / `gate_pedestrian_m` become `decode.gate_m.car` /
    `.pedestrian`. Versions 0 … 3: the keys of `_V1_ADDED`, `_V2_ADDED` and `_V3_ADDED` they
    lack get the values those runs were trained with. Version 0 (unversioned) also: the keys of
    `_V0_MISSING` likewise, and every other key it lacks its dataclass default, as the
    unversioned reader did. Raises FdInputError for an unknown version."""
    version = record.get("config_version", 0)
    if not isinstance(version, int) or isinstance(version, bool) \
            or not 0 <= version <= CONFIG_VERSION:
        raise FdInputError(f"config_version {version!r}: this fd reads run configs of version "
                           f"0 … {CONFIG_VERSION} only")
    out = {k: v for k, v in record.items() if k != "config_version"}
    if version <= 2:
        # version 2 also names the records of the training fast path's commits before the
        # encoder and map keys were merged in: those were trained with pillars and no map
        out = settings.with_missing(out, {**_V1_ADDED, **_V2_ADDED})
    if version <= 3:
        out = settings.with_missing(out, _V3_ADDED)
    if version <= 4 and isinstance(out.get("decode"), dict):  # 4 → 5: per-class gates keyed
        d = dict(out["decode"])
        gates = {c: d.pop(f"gate_{c}_m") for c in CLASSES if f"gate_{c}_m" in d}
        if gates:
            d["gate_m"] = {**to_jsonable(DecodeConfig().gate_m), **gates}
        out = {**out, "decode": d}
    if version == 0:
        out = _with_defaults(settings.with_missing(out, _V0_MISSING), to_jsonable(Config()))
    return out


def _with_defaults(record: Any, defaults: Any) -> Any:
    """`record` with the keys of `defaults` (nested dicts) it lacks taken from there."""
    if not isinstance(record, dict) or not isinstance(defaults, dict):
        return record
    out = {k: _with_defaults(v, defaults.get(k)) for k, v in record.items()}
    return {**{k: v for k, v in defaults.items() if k not in out}, **out}


def config_from_json(record: dict[str, Any], where: str = "config") -> Config:
    """Inverse of `config_to_json`, for records of any version (`migrate_config`). An unknown
    key is an FdInputError naming it (`where`: the record's name, e.g. its path)."""
    return settings.from_jsonable(Config, migrate_config(record), where).validate()
