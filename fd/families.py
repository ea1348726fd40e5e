"""The model families: one typed table, declared once, that `fd train`, `fd infer` and
`fd experiment` dispatch through (torch-free: the training and inference modules are
imported when a family trains or infers).

A family says how its config is made and read back (`make_config` → the JSON record of
`config_to_json`, `read_run_config` of a run folder), which settings its network reads
(`read_settings`; `training_settings` drops the keys that inference may change), which table
its inference writes (`output`), whether it forecasts tracks (`reads_tracks`), and how it
trains and infers. Adding a model: its own module or package (config, train, infer) and one
`Family(...)` entry in `FAMILIES` below (docs/architecture.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from futuredet.config import (
    RECURRENCE_KEYS,
    Method,
    Preset,
    apply_overrides,
    is_inference_key,
    make_config,
)
from futuredet.config import config_from_json as futuredet_from_json
from futuredet.config import config_to_json as futuredet_json
from pipeline.errors import FdInputError
from pipeline.methods import settings_rows
from trajectron import config as trajectron_config

DETECTIONS, PREDICTIONS = "detections", "predictions"


@dataclass(frozen=True)
class Inferred:
    """What one inference wrote, for the methods row: the table, its kind, the resolved config
    (inference overrides applied) and the input it forecast (tracks; None: point clouds)."""

    path: Path
    method: str
    kind: str
    config: dict
    source: Path | None
    result: Any  # the family's own result (timings, counts) for the CLI's summary


@dataclass(frozen=True)
class Family:
    """One model family (module doc). `presets`: it takes --preset; `inference_keys`: the
    settings `fd infer --set` may change (dotted keys, `*` a section)."""

    name: str
    schema: str  # the config schema it reads (its package): variants of one schema share `set`
    output: str  # detections | predictions
    reads_tracks: bool
    presets: bool
    make_config: Callable[[str, Sequence[str]], dict]  # (preset, overrides) → config record
    config_from_json: Callable[[dict], Any]  # config record → the family's Config
    read_run_config: Callable[[Path], dict]  # RUN/config.json → config record
    unused_keys: tuple[str, ...]  # flattened keys the network ignores
    decode_keys: bool  # whether some keys are inference keys (decode-only variants)
    train: Callable[..., Any]  # (cfg | None, data, run, *, resume, max_steps, device, progress)
    infer: Callable[..., Inferred]  # (run, data, out, *, split, method, provenance, …)

    def read_settings(self, config: dict) -> dict[str, str | None]:
        """The flattened settings of `config` that this family's network reads."""
        return {k: v for k, v in settings_rows(config) if k not in self.unused_keys}

    def training_settings(self, config: dict) -> dict[str, str | None]:
        """The settings a trained network depends on: `read_settings` less inference keys."""
        rows = self.read_settings(config)
        return {k: v for k, v in rows.items() if not (self.decode_keys and is_inference_key(k))}

    def inference_overrides(self, config: dict) -> tuple[str, ...]:
        """`key=value` of every inference key of `config` (none for a family without)."""
        if not self.decode_keys:
            return ()
        return tuple(f"{k}={'' if v is None else v}" for k, v in settings_rows(config)
                     if is_inference_key(k))


# --- the futuredet package: detector, FutureDet, FaF* ----------------------------------------


def _fd_config(method: Method, preset: str, overrides: Sequence[str]) -> dict:
    return futuredet_json(apply_overrides(make_config(method, Preset(preset)), overrides))


def _fd_run_config(path: Path) -> dict:
    from futuredet.infer import read_run_config

    return futuredet_json(read_run_config(Path(path) / "config.json"))


def _fd_train(cfg, data, run, **kw):
    from futuredet.train import train

    return train(cfg, data, run, **kw)


def _fd_infer(run, data, out, *, split, method=None, overrides=(), batch_size=2, device=None,
              progress=True, tracks=None, k=None, provenance=None) -> Inferred:
    from futuredet.infer import infer

    r = infer(run, data, out, split=split, method=method, batch_size=batch_size, device=device,
              overrides=tuple(overrides), progress=progress, provenance=provenance)
    return Inferred(r.out, r.method, r.kind, r.config, None, r)


# --- trajectron: forecasts tracks ----------------------------------------------------------


def _tj_config(preset: str, overrides: Sequence[str]) -> dict:
    return trajectron_config.config_to_json(trajectron_config.make_config(overrides))


def _tj_from_json(record: dict) -> Any:
    return trajectron_config.config_from_json(record)


def _tj_run_config(path: Path) -> dict:
    from pipeline.io import read_json

    where = Path(path) / "config.json"
    return trajectron_config.config_to_json(
        trajectron_config.config_from_json(read_json(where, "run config"), str(where)))


def _tj_train(cfg, data, run, **kw):
    from trajectron.train import train

    return train(cfg, data, run, **kw)


def _tj_infer(run, data, out, *, split, method=None, overrides=(), batch_size=None,
              device=None, progress=True, tracks=None, k=5, provenance=None) -> Inferred:
    from trajectron.infer import infer

    r = infer(run, data, tracks, out, split=split, method=method, k=k, device=device,
              provenance=provenance)
    return Inferred(r.path, r.method, PREDICTIONS, {**r.config, "infer": {"k": r.hypotheses}},
                    r.tracks, r)


def _futuredet_family(method: Method) -> Family:
    return Family(name=method.value, schema="futuredet",
                  output=DETECTIONS if method is Method.DETECTOR else PREDICTIONS,
                  reads_tracks=False, presets=True,
                  make_config=functools.partial(_fd_config, method),
                  config_from_json=futuredet_from_json, read_run_config=_fd_run_config,
                  unused_keys=RECURRENCE_KEYS if method is Method.DETECTOR else (),
                  decode_keys=True, train=_fd_train, infer=_fd_infer)


FAMILIES: tuple[Family, ...] = (
    *(_futuredet_family(m) for m in Method),  # detector, futuredet, faf: one config family
    Family(name=trajectron_config.METHOD, schema="trajectron", output=PREDICTIONS, reads_tracks=True,
           presets=False, make_config=_tj_config, config_from_json=_tj_from_json,
           read_run_config=_tj_run_config, unused_keys=(), decode_keys=False,
           train=_tj_train, infer=_tj_infer),
)
NAMES = tuple(f.name for f in FAMILIES)
_BY_NAME = {f.name: f for f in FAMILIES}


def family(name: str) -> Family:
    """The family called `name` (FdInputError naming the known ones otherwise)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise FdInputError(f"model {name!r} is not one of {', '.join(NAMES)}") from None


def same_config_family(a: str, b: str) -> bool:
    """Whether a variant of family `b` inherits the `set` of a base of family `a`: both read
    one config schema (the futuredet package's three methods)."""
    return family(a).schema == family(b).schema
