"""Typed, frozen configuration of the Trajectron++-style forecaster (`fd train --config
trajectron`).

Overrides `section.field=value` (or a bare unique `field=value`) go through
`pipeline.settings`; a run records `config_to_json` (with `CONFIG_VERSION`) as RUN/config.json
and `config_from_json` reads it back strictly (unknown or missing key: FdInputError). The
top-level `method` is fixed to "trajectron", so a run of another model (FutureDet's config) is
refused with one line.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from pipeline import settings
from pipeline.errors import FdInputError
from pipeline.io import to_jsonable
from trajectron.history import HISTORY_STEPS, Radii

METHOD = "trajectron"
CONFIG_VERSION = 4
_FIXED = ("method",)


class LatentObjective(str, enum.Enum):
    """How training takes the decoder's likelihood over the discrete latent z."""

    MIXTURE = "mixture"  # Trajectron++'s: every z decoded, per step log Σ_z q(z|x,y) N(y_t | z)
    SAMPLE = "sample"  # one straight-through Gumbel-softmax draw of z from q (version-1 runs)


class HistoryVelocity(str, enum.Enum):
    """The velocity of the training histories' states (`history.gt_agents`)."""

    PAST = "past"  # backward difference of positions: nothing after the current keyframe
    CENTRAL = "central"  # the devkit's box velocity (next annotation too): versions 1–2


@dataclass(frozen=True)
class DataConfig:
    train_split: str = "train"
    val_split: str = "val"  # per-epoch validation loss (skipped where the workspace lacks it)
    # keyframes of history, current included: 8 at 2 Hz span 3.5 s before the current one
    history_steps: int = HISTORY_STEPS
    history_velocity: HistoryVelocity = HistoryVelocity.PAST
    drop_parked: bool = False  # True: the original's choice, no parked (static) cars in training
    radius_car_car_m: float = 30.0
    radius_car_pedestrian_m: float = 20.0
    radius_pedestrian_pedestrian_m: float = 10.0
    step_dt_s: float = 0.5  # Δt of the dynamics (2 Hz keyframes)

    def radii(self) -> Radii:
        return Radii(self.radius_car_car_m, self.radius_car_pedestrian_m,
                     self.radius_pedestrian_pedestrian_m)


@dataclass(frozen=True)
class ModelConfig:
    history_hidden: int = 32  # LSTM history encoder
    edge_hidden: int = 16  # LSTM neighbour encoder per edge type
    attention_dim: int = 16  # additive attention over edge types
    class_embedding: int = 4
    latent_values: int = 25  # discrete latent z
    future_hidden: int = 16  # bidirectional GRU future encoder of q(z | x, y)
    decoder_hidden: int = 64  # GRU decoder
    mlp_hidden: int = 32  # p(z | x), q(z | x, y)
    min_log_std: float = -5.0  # clamp of the controls' log-std
    max_log_std: float = 3.0
    position_var_floor_m2: float = 1e-3  # added to the integrated position covariance
    # cars: the unicycle's initial heading is the box's + tanh(w·x + b) rad, w, b learned (the
    # original's unicycle_initializer; zero-initialised here, so untrained it is the box's)
    heading_offset: bool = True


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 12
    batch_size: int = 256
    lr: float = 3e-3  # AdamW, cosine decay to lr_min_ratio · lr
    lr_min_ratio: float = 0.05
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    objective: LatentObjective = LatentObjective.MIXTURE
    kl_weight: float = 1.0  # β (the final β when kl_anneal)
    # Trajectron++'s schedules (its int_ee: kl_weight 100, both on), off by default (fd's):
    # β(s) = kl_weight_start + (kl_weight − kl_weight_start) · σ((s − kl_crossover) / divisor)
    kl_anneal: bool = False
    kl_weight_start: float = 0.0
    kl_crossover: int = 400
    kl_sigmoid_divisor: float = 4.0
    # training only: mean-zero latent logits clamped to ±c(s), c by the same sigmoid
    z_logit_clip: bool = False
    z_logit_clip_start: float = 0.05
    z_logit_clip_final: float = 5.0
    z_logit_clip_crossover: int = 300
    z_logit_clip_divisor: float = 5.0
    # Trajectron++'s dropout (training only; 1 = off): the probability of keeping an element of
    # the RNN encoders' outputs (history, edges, combined edges, future) and of the p(z | x),
    # q(z | x, y) MLPs' hidden layers (its rnn_kwargs.dropout_keep_prob, MLP_dropout_keep_prob)
    rnn_keep_prob: float = 0.75
    mlp_keep_prob: float = 0.9
    mutual_info_weight: float = 1.0  # weight of I(x; z) of p(z | x) in the ELBO (Trajectron++: 1)
    free_bits: float = 0.07  # KL(q ‖ p) floor (nats per agent, batch mean), Trajectron++'s kl_min
    gumbel_tau: float = 0.5  # Gumbel-softmax temperature (objective = sample)
    seed: int = 0
    log_every: int = 10  # optimizer steps between train_log rows
    threads: int = 2  # torch CPU threads (0: torch's default)


@dataclass(frozen=True)
class Config:
    method: str = METHOD
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> Config:
        if self.method != METHOD:
            raise FdInputError(f"config method {self.method!r} is not {METHOD!r}")
        d, m, t = self.data, self.model, self.train
        checks = [(d.history_steps >= 1, "data.history_steps must be ≥ 1"),
                  (d.step_dt_s > 0, "data.step_dt_s must be > 0"),
                  (min(d.radius_car_car_m, d.radius_car_pedestrian_m,
                       d.radius_pedestrian_pedestrian_m) >= 0, "radii must be ≥ 0"),
                  (m.latent_values >= 1, "model.latent_values must be ≥ 1"),
                  (min(m.history_hidden, m.edge_hidden, m.attention_dim, m.class_embedding,
                       m.future_hidden, m.decoder_hidden, m.mlp_hidden) >= 1,
                   "model sizes must be ≥ 1"),
                  (m.min_log_std < m.max_log_std, "model.min_log_std must be < max_log_std"),
                  (m.position_var_floor_m2 > 0, "model.position_var_floor_m2 must be > 0"),
                  (t.epochs >= 1 and t.batch_size >= 1, "train.epochs, batch_size must be ≥ 1"),
                  (t.lr > 0 and 0 < t.lr_min_ratio <= 1, "train.lr > 0, 0 < lr_min_ratio ≤ 1"),
                  (t.gumbel_tau > 0, "train.gumbel_tau must be > 0"),
                  (0 < t.rnn_keep_prob <= 1 and 0 < t.mlp_keep_prob <= 1,
                   "train.rnn_keep_prob and mlp_keep_prob must be in (0, 1]"),
                  (t.kl_sigmoid_divisor > 0 and t.z_logit_clip_divisor > 0
                   and 0 < t.z_logit_clip_start and 0 < t.z_logit_clip_final,
                   "the sigmoid divisors and logit clips must be > 0"),
                  (min(t.free_bits, t.kl_weight, t.mutual_info_weight) >= 0,
                   "free_bits, kl_weight, mutual_info_weight must be ≥ 0"),
                  (t.log_every >= 1 and t.threads >= 0, "log_every ≥ 1, threads ≥ 0")]
        for ok, msg in checks:
            if not ok:
                raise FdInputError(f"trajectron config: {msg}")
        return self


def sigmoid_anneal(start: float, final: float, center: float, divisor: float,
                   step: int) -> float:
    """Trajectron++'s sigmoid schedule: start + (final − start) · σ((step − center) / divisor)."""
    return start + (final - start) / (1.0 + math.exp(-(step - center) / divisor))


def kl_weight_at(t: TrainConfig, step: int | None) -> float:
    """β at optimizer step `step` (None: the final β, used for validation)."""
    if not t.kl_anneal or step is None:
        return t.kl_weight
    return sigmoid_anneal(t.kl_weight_start, t.kl_weight, t.kl_crossover, t.kl_sigmoid_divisor,
                          step)


def logit_clip_at(t: TrainConfig, step: int | None) -> float | None:
    """The clamp of the mean-zero latent logits at `step` (None: no clamp — off, or not
    training)."""
    if not t.z_logit_clip or step is None:
        return None
    return sigmoid_anneal(t.z_logit_clip_start, t.z_logit_clip_final, t.z_logit_clip_crossover,
                          t.z_logit_clip_divisor, step)


def make_config(overrides: Iterable[str] = ()) -> Config:
    """The default config with `key=value` overrides applied (FdInputError on a bad key)."""
    return apply_overrides(Config(), overrides)


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    return settings.apply_overrides(cfg, overrides, fixed=_FIXED).validate()


def config_to_json(cfg: Config) -> dict[str, Any]:
    return {"config_version": CONFIG_VERSION, **to_jsonable(cfg)}


# Keys added since a version, with the values runs of that version were trained with
_V3_ADDED = {("model", "heading_offset"): False, ("train", "rnn_keep_prob"): 1.0,
             ("train", "mlp_keep_prob"): 1.0}
_V2_ADDED = {("data", "history_velocity"): HistoryVelocity.CENTRAL.value, **_V3_ADDED,
             **{("train", k): v for k, v in (
                 ("kl_anneal", False), ("kl_weight_start", 0.0), ("kl_crossover", 400),
                 ("kl_sigmoid_divisor", 4.0), ("z_logit_clip", False),
                 ("z_logit_clip_start", 0.05), ("z_logit_clip_final", 5.0),
                 ("z_logit_clip_crossover", 300), ("z_logit_clip_divisor", 5.0))}}
_V1_ADDED = {("train", "objective"): LatentObjective.SAMPLE.value,
             ("train", "mutual_info_weight"): 0.0, **_V2_ADDED}


def config_from_json(record: Any, where: str = "config") -> Config:
    """Inverse of `config_to_json` (a version-1 / 2 / 3 record gets the `_V1_ADDED` /
    `_V2_ADDED` / `_V3_ADDED` values); a record of another model or an unknown version is one
    FdInputError."""
    if not isinstance(record, dict):
        raise FdInputError(f"{where}: not a config record")
    if record.get("method") != METHOD:
        raise FdInputError(f"{where} is a run of {record.get('method')!r}, not {METHOD!r}; "
                           "give a run trained with `fd train --config trajectron`")
    version = record.get("config_version")
    if version not in (1, 2, 3, CONFIG_VERSION) or isinstance(version, bool):
        raise FdInputError(f"{where}: trajectron config_version {version!r}; this fd reads "
                           f"versions 1 … {CONFIG_VERSION}")
    body = {k: v for k, v in record.items() if k != "config_version"}
    added = {1: _V1_ADDED, 2: _V2_ADDED, 3: _V3_ADDED}.get(version)
    if added:
        body = settings.with_missing(body, added)
    return settings.from_jsonable(Config, body, where).validate()
