"""Parsing an experiment TOML (pure): `parse_experiment` / `load_experiment` → ExperimentSpec.

    [experiment]   name, split, classes, tables (results | breakdown | ablation), max_range_m,
                   bootstrap, seeds (the default of every group that trains)
    [base]         name, model, preset, set = {key = value, …}, baselines, tracks, k, seeds
    [variants.N]   model, preset, set, retrain, baselines, tracks, k, seeds

A variant of the base's config schema (`fd.families`: detector / futuredet / faf) applies its
`set` on top of the base's; a variant of another schema (trajectron) has its own.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomllib

from fd.executors.resources import parse_executor_table
from fd.families import NAMES, same_config_family
from futuredet.config import Method, Preset
from pipeline.classes import CLASSES
from pipeline.errors import FdInputError
from pipeline.evaluate.config import MAX_SEED, check_max_range, make_bootstrap
from pipeline.schemas import check_method_name

TABLES = ("results", "breakdown", "ablation")
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,60}$")  # no `+`: `<name>+cv`, `<name>+track` stay unique

_EXPERIMENT_KEYS = {"name", "split", "classes", "tables", "noise", "max_range_m", "bootstrap",
                    "seeds"}
NOISE_GONE = ("experiment.noise is gone: train the base with several seeds instead, "
              "`seeds = [0, 1]` in [base] (one run per seed; the reports show mean ± sd and "
              "an interval over seeds and clusters), and remove the noise variant")
# cluster-bootstrap resamples of the grid's evaluation: every method on the same resamples, so
# the ablation table's Δ to the base has its paired 95 % interval (docs/metric.md)
BOOTSTRAP = 1000
_BASE_KEYS = {"name", "model", "preset", "set", "baselines", "tracks", "k", "seeds"}
_VARIANT_KEYS = _BASE_KEYS - {"name"} | {"retrain"}


@dataclass(frozen=True)
class VariantSpec:
    """One row of the grid as declared: `overrides` are `key=value` texts in file order."""

    name: str
    model: str = Method.FUTUREDET.value
    preset: str = Preset.CPU.value
    overrides: tuple[str, ...] = ()
    retrain: bool = False  # train even where only inference keys differ from the base
    baselines: tuple[str, ...] = ("cv",)  # detector: forecasts by fd run-baselines
    tracks: str | None = None  # trajectron: the detector variant whose detections are tracked
    k: int = 5  # trajectron: hypotheses per detection
    declared: frozenset[str] = frozenset()  # the keys the TOML gave (for "overrides nothing")
    seeds: tuple[int, ...] | None = None  # train.seed of each run of the group (None: not given)


@dataclass(frozen=True)
class ExperimentSpec:
    """A parsed experiment TOML."""

    name: str
    path: str
    text: str
    base: VariantSpec
    variants: tuple[VariantSpec, ...]
    split: str = "val"
    classes: tuple[str, ...] = CLASSES
    tables: tuple[str, ...] = ("results",)
    seeds: tuple[int, ...] | None = None  # [experiment] seeds: default of every trained group
    max_range_m: float | None = None  # evaluation: every class's range capped at this (m)
    bootstrap: int = BOOTSTRAP  # evaluation: cluster-bootstrap resamples (0: no intervals)



# --- parsing and resolution (pure) ---------------------------------------------------------


def _where(path: str) -> str:
    return Path(path).name


def _unknown(table: dict, allowed: set[str], where: str, prefix: str) -> None:
    bad = sorted(set(table) - allowed)
    if bad:
        raise FdInputError(f"{where}: unknown key {prefix}{bad[0]!r} (known: "
                           f"{', '.join(sorted(allowed))})")


def _set_text(value: Any, key: str, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float, str)):
        if isinstance(value, float) and not math.isfinite(value):
            raise FdInputError(f"{where}: set {key}: {value} is not a finite number")
        return str(value)
    if isinstance(value, list) and all(isinstance(v, (int, float, str)) and
                                       not isinstance(v, bool) for v in value):
        return ",".join(str(v) for v in value)
    raise FdInputError(f"{where}: set {key}: expected a value or a list of values, got "
                       f"{type(value).__name__}")


def _overrides(table: Any, where: str, prefix: str = "") -> list[str]:
    """A `set` table (nested or dotted keys) → `key=value` texts in file order."""
    if not isinstance(table, dict):
        raise FdInputError(f"{where}: `set` must be a table of key = value")
    out = []
    for k, v in table.items():
        key = f"{prefix}{k}"
        out += _overrides(v, where, key + ".") if isinstance(v, dict) else \
            [f"{key}={_set_text(v, key, where)}"]
    return out


def _string(value: Any, key: str, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise FdInputError(f"{where}: {key} must be a non-empty string")
    return value


def _strings(value: Any, key: str, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise FdInputError(f"{where}: {key} must be a non-empty list of strings")
    return tuple(value)


def parse_seeds(value: Any, key: str, where: str) -> tuple[int, ...]:
    """`seeds = [0, 1, 2]`: a non-empty list of distinct integers in 0 … 2³² − 1."""
    if not isinstance(value, list) or not value:
        raise FdInputError(f"{where}: {key} must be a non-empty list of integers, e.g. "
                           "[0, 1, 2]")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= MAX_SEED:
            raise FdInputError(f"{where}: {key}: {v!r} is not an integer seed in 0 … "
                               f"{MAX_SEED}")
    dup = sorted({v for v in value if value.count(v) > 1})
    if dup:
        raise FdInputError(f"{where}: {key}: seed {dup[0]} is given twice")
    return tuple(value)


def _variant(name: str, table: Any, where: str, base: VariantSpec | None) -> VariantSpec:
    label = "[base]" if base is None else f"[variants.{name}]"
    if not isinstance(table, dict):
        raise FdInputError(f"{where}: {label} must be a table")
    _unknown(table, _BASE_KEYS if base is None else _VARIANT_KEYS, where,
             "base." if base is None else f"variants.{name}.")
    if not _NAME.match(name):
        raise FdInputError(f"{where}: variant name {name!r}: use 1 … 60 letters, digits, _ "
                           "and -")
    check_method_name(name)
    model = table.get("model", base.model if base else Method.FUTUREDET.value)
    if model not in NAMES:
        raise FdInputError(f"{where}: {label} model {model!r} is not one of {', '.join(NAMES)}")
    preset = table.get("preset", base.preset if base else Preset.CPU.value)
    if preset not in [p.value for p in Preset]:
        raise FdInputError(f"{where}: {label} preset {preset!r} is not one of "
                           + ", ".join(p.value for p in Preset))
    own = _overrides(table.get("set", {}), f"{where}: {label}")
    inherit = base is not None and same_config_family(base.model, model)
    retrain = table.get("retrain", False)
    if not isinstance(retrain, bool):
        raise FdInputError(f"{where}: {label} retrain must be true or false")
    k = table.get("k", base.k if base else 5)
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 25:
        raise FdInputError(f"{where}: {label} k must be an integer in 1..25")
    baselines = _strings(table["baselines"], "baselines", f"{where}: {label}") \
        if "baselines" in table else (base.baselines if base else ("cv",))
    tracks = _string(table["tracks"], "tracks", f"{where}: {label}") if "tracks" in table \
        else None
    return VariantSpec(name=name, model=model, preset=preset,
                       overrides=tuple((base.overrides if inherit else ()) + tuple(own)),
                       retrain=retrain, baselines=baselines, tracks=tracks, k=k,
                       declared=frozenset(table),
                       seeds=parse_seeds(table["seeds"], f"{label} seeds", where)
                       if "seeds" in table else None)


def parse_experiment(text: str, path: str = "experiment.toml") -> ExperimentSpec:
    """The experiment TOML `text` → ExperimentSpec. Raises FdInputError (one line naming the
    file) for a syntax error, an unknown key, a bad value or two variants of one name."""
    where = _where(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"Cannot declare \('variants', '([^']*)'\) twice", msg)
        if m:
            raise FdInputError(f"{where}: two variants named {m.group(1)!r}") from None
        raise FdInputError(f"{where}: TOML syntax error: {msg}") from None
    _unknown(doc, {"experiment", "base", "variants", "executor"}, where, "")
    parse_executor_table(doc.get("executor", {}), where)  # docs/cluster.md "Resources"
    exp = doc.get("experiment", {})
    if not isinstance(exp, dict):
        raise FdInputError(f"{where}: [experiment] must be a table")
    _unknown(exp, _EXPERIMENT_KEYS, where, "experiment.")
    if "base" not in doc:
        raise FdInputError(f"{where}: no [base] table")
    base_table = doc["base"]
    base_name = base_table.get("name", "base") if isinstance(base_table, dict) else "base"
    base = _variant(_string(base_name, "base.name", where), base_table, where, None)
    variants_doc = doc.get("variants", {})
    if not isinstance(variants_doc, dict):
        raise FdInputError(f"{where}: [variants] must hold tables [variants.NAME]")
    variants = tuple(_variant(n, t, where, base) for n, t in variants_doc.items())
    names = [base.name] + [v.name for v in variants]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise FdInputError(f"{where}: two variants named {dup[0]!r} (the base's name is "
                           f"{base.name!r})")
    name = _string(exp.get("name", Path(path).stem), "experiment.name", where)
    if not _NAME.match(name):
        raise FdInputError(f"{where}: experiment.name {name!r}: use letters, digits, _ and -")
    classes = _strings(exp.get("classes", list(CLASSES)), "experiment.classes", where)
    for c in classes:
        if c not in CLASSES:
            raise FdInputError(f"{where}: experiment.classes: unknown class {c!r}")
    tables = _strings(exp.get("tables", ["results"]), "experiment.tables", where)
    for t in tables:
        if t not in TABLES:
            raise FdInputError(f"{where}: experiment.tables: {t!r} is not one of "
                               + ", ".join(TABLES))
    if "noise" in exp:
        raise FdInputError(f"{where}: {NOISE_GONE}")
    seeds = parse_seeds(exp["seeds"], "experiment.seeds", where) if "seeds" in exp else None
    bootstrap = exp.get("bootstrap", BOOTSTRAP)
    try:
        max_range_m = check_max_range(exp.get("max_range_m"), "experiment.max_range_m")
        make_bootstrap(bootstrap)
    except FdInputError as exc:
        raise FdInputError(f"{where}: {str(exc).replace('--bootstrap', 'experiment.bootstrap')}"
                           ) from None
    return ExperimentSpec(name=name, path=str(path), text=text, base=base, variants=variants,
                          split=_string(exp.get("split", "val"), "experiment.split", where),
                          classes=classes, tables=tables, seeds=seeds, max_range_m=max_range_m,
                          bootstrap=int(bootstrap))


def load_experiment(path: Path) -> ExperimentSpec:
    """`parse_experiment` of a file (missing or unreadable: FdInputError)."""
    path = Path(path)
    if not path.is_file():
        raise FdInputError(f"experiment file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise FdInputError(f"cannot read experiment file {path}: {exc}") from exc
    return parse_experiment(text, str(path))

