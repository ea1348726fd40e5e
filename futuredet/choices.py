"""The choices of `futuredet.config`: its enums, the key lists that say which settings a
trained network does not depend on, and the run-record versions with the values older runs
were trained with (`futuredet.config.migrate_config` reads them). `futuredet.config`
re-exports the public names."""

from __future__ import annotations

import enum


class Method(str, enum.Enum):
    DETECTOR = "detector"  # current-frame CenterPoint detector
    FUTUREDET = "futuredet"  # detection at t … t+6 with backcast velocities
    FAF = "faf"  # FaF*: per-step velocities regressed at the current detection


class Preset(str, enum.Enum):
    CPU = "cpu"  # 0.4 m pillars over ±51.2 m (256×256), small backbone
    NUSCENES = "nuscenes"  # paper scale: 0.2 m pillars (512×512), CenterPoint-PP backbone


class Precision(str, enum.Enum):
    AUTO = "auto"  # bf16 autocast where the CPU has bf16 units (or on CUDA), else fp32
    FP32 = "fp32"
    BF16 = "bf16"


class MemoryFormat(str, enum.Enum):
    """Tensor layout of the BEV feature maps (the numbers are the same; the speed is not)."""

    AUTO = "auto"  # channels_last with bf16 autocast or on CUDA, else contiguous
    CHANNELS_LAST = "channels_last"  # NHWC: oneDNN's fast path with bf16 / AVX-512 / AMX
    CONTIGUOUS = "contiguous"  # NCHW: ~2× faster convolution backward in fp32 on AVX2 CPUs


class RankMode(str, enum.Enum):
    """How a FutureDet trajectory is scored from its per-step detection scores."""

    LAST = "last"
    FIRST = "first"
    MEAN = "mean"
    PRODUCT = "product"


class CvHypothesis(str, enum.Enum):
    """Which FutureDet current detections get a constant-velocity future (their step-0 box
    and velocity held constant) besides their backcast chains."""

    FALLBACK = "fallback"  # only detections that no backcast chain reaches (the paper)
    ALWAYS = "always"  # every detection: ranked after its chains, so K = 1 is unchanged


class Encoder(str, enum.Enum):
    """The point encoder in front of the BEV backbone."""

    PILLARS = "pillars"  # PointPillars (`futuredet.pillars`)
    VOXEL = "voxel"  # mean-of-points voxels + dense 3D convolutions (`futuredet.voxels`)


class PasteLevel(str, enum.Enum):
    """What copy-paste pastes of a database entry (each with its points at the keyframe)."""

    TRAJECTORY = "trajectory"  # all 7 boxes: the pasted object's future is supervised too
    OBJECT = "object"  # step 0's box only (CenterPoint's GT sampling): no future boxes


class WarpCarry(str, enum.Enum):
    """What a cell carries on to the next step of FutureDet's warped recurrence."""

    STRONGEST = "strongest"  # the displacement of the arrival with the highest objectness
    MEAN = "mean"  # the objectness-weighted mean of the arrivals (older runs: `migrate_config`)


# Settings that `fd infer --set` may change on a trained run: the network's weights do not
# depend on them. decode.*: peak decoding, association and ranking; data.nsweeps,
# data.allow_missing_sweeps, data.remove_close_m: which LiDAR returns are read (sweep files the
# data has, returns off its own ego vehicle); data.point_cache, train.precision,
# train.memory_format: how they are read, autocast and tensor layout (same numbers).
INFERENCE_KEYS = ("decode.*", "data.nsweeps", "data.allow_missing_sweeps", "data.remove_close_m",
                  "data.point_cache", "train.precision", "train.memory_format")


# Keys read only by the recurrence between forecast steps (`futuredet.model`'s recurrent
# blocks, the warp targets of `futuredet.targets`, `futuredet.rollout`): the one-step
# detector's network and training do not depend on them.
RECURRENCE_KEYS = ("model.recurrent", "model.recurrent_channels", "model.recurrent_dilation",
                   "model.step_kernel",
                   "model.warp_modes", "model.warp_max_code", "model.warp_carry")


def is_inference_key(path: str) -> bool:
    """Whether the dotted config path `path` is one of `INFERENCE_KEYS`."""
    return any(path == k or (k.endswith(".*") and path.startswith(k[:-1])) for k in INFERENCE_KEYS)


# Version of the config.json record a run writes. Adding, removing or renaming a field bumps
# it, with a step in `migrate_config` that turns older records into the new layout (giving
# an added field the value older runs were trained with).
CONFIG_VERSION = 5

# Version 0 (no config_version: runs written before it existed): keys those runs may lack, with
# the values they were trained with (they predate the field, whose default differs)
_V0_MISSING = {("model", "warp_modes"): 0,  # before the warped recurrence
               ("target", "step0_weight"): 1.0,  # before the step-0 loss weight
               ("model", "warp_carry"): WarpCarry.MEAN.value}  # before the strongest arrival
# Version 1 → 2: keys added, with the values version-1 runs were trained with (pillars, no
# map — the voxel keys are unused by pillars —, channels_last, eager, sweeps read from files)
_V1_ADDED = {("model", "encoder"): Encoder.PILLARS.value, ("model", "map_channel"): False,
             ("model", "voxel_z_m"): 1.0, ("model", "voxel_channels"): [16, 32],
             ("train", "memory_format"): MemoryFormat.CHANNELS_LAST.value,
             ("train", "compile"): False,
             ("data", "point_cache"): False}
# Version 2 → 3: keys added, with the values version-2 runs were trained with
_V2_ADDED = {("data", "paste_level"): PasteLevel.TRAJECTORY.value}
# Version 3 → 4: keys added, with the values version-3 runs were trained with
_V3_ADDED = {("model", "step_kernel"): 3}
# Version 4 → 5: the per-class gates keyed by class (`migrate_config` renames them)
