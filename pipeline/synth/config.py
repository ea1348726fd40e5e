"""Configuration of the simulated world: the dataset-level `SynthConfig` and the motion-mix presets."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

SWEEP_HZ = 20  # LIDAR_TOP rate
KEYFRAME_EVERY = 10  # every 10th sweep is a keyframe (2 Hz)
SWEEP_US = 1_000_000 // SWEEP_HZ  # 50 000 µs between sweeps


class MotionMix(str, enum.Enum):
    """Which behaviour mix the agents follow (see `MotionParams`)."""

    DEFAULT = "default"  # resembles nuScenes cars: mostly parked, many straight, some non-linear
    MULTIMODAL = "multimodal"  # turns / stops / lane changes common, intersections multi-modal


@dataclass(frozen=True)
class MotionParams:
    """Agent counts and behaviour probabilities of one motion-mix preset.

    Counts are of *useful* agents: ones that come within the annotation range of the ego
    vehicle at some keyframe (candidates that never do are not kept).
    """

    parked_cars: int  # along kerbside parking strips and in parking lots
    moving_cars: int
    walking_peds: int
    standing_peds: int
    p_turn: float  # at a junction where straight on is possible: probability of a turn
    p_lane_change: float  # per moving car: one smooth lane change
    p_stop: float  # per moving car: brake to a stop before a junction, wait, go again
    p_speed_change: float  # per moving car: accelerate or brake to a new cruise speed
    intersection_slowdown: bool  # every car slows to `junction_speed_mps` through a junction,
    # turning or not: the history does not reveal the choice (genuinely multi-modal)
    near_junction: float  # fraction of moving cars spawned 15–60 m before a junction


PRESETS: dict[MotionMix, MotionParams] = {
    MotionMix.DEFAULT: MotionParams(
        parked_cars=55, moving_cars=18, walking_peds=12, standing_peds=8,
        p_turn=0.1, p_lane_change=0.05, p_stop=0.08, p_speed_change=0.08,
        intersection_slowdown=False, near_junction=0.2),
    MotionMix.MULTIMODAL: MotionParams(
        parked_cars=4, moving_cars=30, walking_peds=12, standing_peds=4,
        p_turn=2.0 / 3.0, p_lane_change=0.35, p_stop=0.3, p_speed_change=0.35,
        intersection_slowdown=True, near_junction=0.7),
}


@dataclass(frozen=True)
class LidarParams:
    """A spinning LiDAR like nuScenes' Velodyne HDL-32E (defaults)."""

    beams: int = 32
    elevation_min_deg: float = -30.0
    elevation_max_deg: float = 10.0
    azimuth_steps: int = 1000  # rays per beam per revolution
    min_range_m: float = 1.0
    max_range_m: float = 80.0
    range_noise_m: float = 0.02  # Gaussian σ of the range
    dropout: float = 0.03  # random return loss, grows with range (× (1 + 3 (r / max)²))


@dataclass(frozen=True)
class SynthConfig:
    """A simulated nuScenes-format dataset. Deterministic for `seed` (byte-identical files)."""

    scenes: int = 20
    duration_s: float = 20.0  # keyframes at 0, 0.5, … duration_s (41 for 20 s)
    seed: int = 0
    version: str = "v1.0-synth"
    motion_mix: MotionMix = MotionMix.DEFAULT
    lidar: LidarParams = field(default_factory=LidarParams)
    val_fraction: float = 0.2  # last ⌈fraction · scenes⌉ scenes form `val` (20 → 16 / 4)
    annotation_range_m: float = 70.0  # agents within this BEV distance of the ego are annotated

    @property
    def params(self) -> MotionParams:
        return PRESETS[self.motion_mix]

    @property
    def n_keyframes(self) -> int:
        return round(self.duration_s * 2) + 1

    @property
    def n_sweeps(self) -> int:
        return (self.n_keyframes - 1) * KEYFRAME_EVERY + 1


# Measured on the default world (benchmarks/synth.py, docs/results/synth_world.md and
# throughput.md): 512 KiB of point file per sweep of 32 × 1000 rays (≈ 26k returns × 20 bytes),
# tables ≈ 3 KiB per sweep, ≈ 12 ms of one core per sweep of 32 000 rays.
BYTES_PER_RAY = 512 * 1024 / 32_000
TABLE_BYTES_PER_SWEEP = 3 * 1024
CORE_S_PER_RAY = 0.012 / 32_000


@dataclass(frozen=True)
class SynthEstimate:
    """What `fd synth` is about to write: sweeps, bytes on disk (±15 %: the returns per ray
    depend on the scene), and seconds on `workers` idle cores."""

    sweeps: int
    bytes: int
    seconds: float


def estimate(config: SynthConfig, workers: int = 1) -> SynthEstimate:
    """The size and time of `config` from the measured per-ray constants above."""
    sweeps = config.scenes * config.n_sweeps
    rays = config.lidar.beams * config.lidar.azimuth_steps
    size = sweeps * (rays * BYTES_PER_RAY + TABLE_BYTES_PER_SWEEP)
    per_core = sweeps * rays * CORE_S_PER_RAY
    return SynthEstimate(sweeps, int(size), per_core / max(1, min(workers, config.scenes)))
