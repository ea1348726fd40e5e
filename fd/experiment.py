"""`fd experiment`: a grid of training runs and decodings declared in a TOML file, trained,
inferred, evaluated together and reported, resumable at every stage.

The TOML (README "fd experiment" lists every key):

    [experiment]   name, split, classes, tables (results | breakdown | ablation), noise,
                   max_range_m
    [base]         name, model, preset, set = {key = value, …}, baselines, tracks, k
    [variants.N]   model, preset, set, retrain, baselines, tracks, k

A variant of the base's model family (detector / futuredet / faf) applies its `set` on top of
the base's; a trajectron variant has its own config. A variant whose settings differ from the
base's in `futuredet.config.INFERENCE_KEYS` only (and `retrain` is false) is decode-only: it
infers with the base's trained run. Parsing and resolution (`parse_experiment`,
`resolve_experiment`) are pure; `run_experiment` and `experiment_status` touch the files.

Out folder E (a workspace of its own for `fd query -w E` and `fd report --workspace E`):
    experiment.json                 the resolved experiment (TOML text, configs, --max-steps)
    runs/<variant>/                 training runs (fd train's run folders)
    detections/, predictions/, tracks/   the grid's tables, one file per variant
    methods/, method_settings/      what produced each method (`pipeline.methods`)
    eval/                           ONE evaluation of every current prediction (K = 1 and 5)
    report.md                       the tables the TOML names
    state/<stage>.json              each finished stage's key: a hash of its settings and of
                                    the keys of the stages it read

A stage runs when its key differs from the one recorded (or its output is gone), so a rerun
after an interrupt continues, a completed grid reruns without writing a file, and a change
upstream (a decode setting, a longer --max-steps) redoes exactly the stages below it.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from futuredet.config import (
    INFERENCE_KEYS,
    RECURRENCE_KEYS,
    Method,
    Preset,
    apply_overrides,
    is_inference_key,
    make_config,
)
from futuredet.config import config_to_json as futuredet_json
from pipeline.errors import FdInputError
from pipeline.evaluate.config import check_max_range
from pipeline.io import read_json, to_jsonable, write_bytes_atomic, write_json_atomic
from pipeline.methods import record_methods, settings_rows
from pipeline.schemas import ObjectClass, check_method_name
from pipeline.workspace import PREPARE_CONFIG, Workspace

FUTUREDET_MODELS = tuple(m.value for m in Method)  # one config family: detector, futuredet, faf
TRAJECTRON = "trajectron"
MODELS = (*FUTUREDET_MODELS, TRAJECTRON)
TABLES = ("results", "breakdown", "ablation")
KS = (1, 5)
RECORD = "experiment.json"
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,60}$")  # no `+`: `<name>+cv`, `<name>+track` stay unique

_EXPERIMENT_KEYS = {"name", "split", "classes", "tables", "noise", "max_range_m"}
_BASE_KEYS = {"name", "model", "preset", "set", "baselines", "tracks", "k"}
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


@dataclass(frozen=True)
class ExperimentSpec:
    """A parsed experiment TOML."""

    name: str
    path: str
    text: str
    base: VariantSpec
    variants: tuple[VariantSpec, ...]
    split: str = "val"
    classes: tuple[str, ...] = ("car", "pedestrian")
    tables: tuple[str, ...] = ("results",)
    noise: str | None = None  # a variant: the base with another train.seed
    max_range_m: float | None = None  # evaluation: every class's range capped at this (m)


@dataclass(frozen=True)
class Variant:
    """A resolved row of the grid."""

    spec: VariantSpec
    role: str  # base | variant | noise
    config: dict  # the resolved config record (config_to_json)
    run: str  # the variant whose training run it infers with (itself, or the base)
    inference: tuple[str, ...] = ()  # key=value of every inference key (futuredet family)
    needs: tuple[str, ...] = ()  # variants whose outputs it reads (run owner, tracks source)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def model(self) -> str:
        return self.spec.model

    @property
    def trains(self) -> bool:
        return self.run == self.name

    @property
    def kind(self) -> str:
        """The table its inference writes."""
        return "detections" if self.model == Method.DETECTOR.value else "predictions"

    @property
    def evaluated(self) -> tuple[str, ...]:
        """The methods it contributes to the evaluation."""
        if self.model == Method.DETECTOR.value:
            return tuple(f"{self.name}+{b}" for b in self.spec.baselines)
        return (self.name,)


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
    if model not in MODELS:
        raise FdInputError(f"{where}: {label} model {model!r} is not one of {', '.join(MODELS)}")
    preset = table.get("preset", base.preset if base else Preset.CPU.value)
    if preset not in [p.value for p in Preset]:
        raise FdInputError(f"{where}: {label} preset {preset!r} is not one of "
                           + ", ".join(p.value for p in Preset))
    own = _overrides(table.get("set", {}), f"{where}: {label}")
    inherit = base is not None and base.model in FUTUREDET_MODELS and model in FUTUREDET_MODELS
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
                       declared=frozenset(table))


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
    _unknown(doc, {"experiment", "base", "variants"}, where, "")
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
    classes = _strings(exp.get("classes", ["car", "pedestrian"]), "experiment.classes", where)
    for c in classes:
        if c not in [o.value for o in ObjectClass]:
            raise FdInputError(f"{where}: experiment.classes: unknown class {c!r}")
    tables = _strings(exp.get("tables", ["results"]), "experiment.tables", where)
    for t in tables:
        if t not in TABLES:
            raise FdInputError(f"{where}: experiment.tables: {t!r} is not one of "
                               + ", ".join(TABLES))
    noise = exp.get("noise")
    if noise is not None:
        noise = _string(noise, "experiment.noise", where)
        if noise not in names[1:]:
            raise FdInputError(f"{where}: experiment.noise {noise!r} is not a variant")
    try:
        max_range_m = check_max_range(exp.get("max_range_m"), "experiment.max_range_m")
    except FdInputError as exc:
        raise FdInputError(f"{where}: {exc}") from None
    return ExperimentSpec(name=name, path=str(path), text=text, base=base, variants=variants,
                          split=_string(exp.get("split", "val"), "experiment.split", where),
                          classes=classes, tables=tables, noise=noise, max_range_m=max_range_m)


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


def _resolved_config(v: VariantSpec, where: str) -> dict:
    """The config record a variant trains / infers with (bad keys: FdInputError)."""
    label = f"{where}: variant {v.name}"
    try:
        if v.model == TRAJECTRON:
            from trajectron.config import config_to_json
            from trajectron.config import make_config as trajectron_config

            return config_to_json(trajectron_config(v.overrides))
        return futuredet_json(apply_overrides(make_config(Method(v.model), Preset(v.preset)),
                                              v.overrides))
    except FdInputError as exc:
        raise FdInputError(f"{label}: {str(exc).removeprefix('--set: ')}") from None


def training_settings(model: str, config: dict) -> dict[str, str | None]:
    """The settings a trained network depends on: every flattened key but the inference
    keys (`futuredet.config.INFERENCE_KEYS`; trajectron has none) and, for the detector, the
    recurrence's (`RECURRENCE_KEYS`), so that a base's `model.warp_modes` does not make the
    grid's detector count as changed."""
    rows = read_settings(model, config)
    if model == TRAJECTRON:
        return rows
    return {k: v for k, v in rows.items() if not is_inference_key(k)}


def read_settings(model: str, config: dict) -> dict[str, str | None]:
    """The flattened settings of `config` that `model` reads: all but `RECURRENCE_KEYS` for
    the detector."""
    unused = RECURRENCE_KEYS if model == Method.DETECTOR.value else ()
    return {k: v for k, v in settings_rows(config) if k not in unused}


def _inference_overrides(config: dict) -> tuple[str, ...]:
    """`key=value` of every inference key of a futuredet-family config record."""
    return tuple(f"{k}={'' if v is None else v}" for k, v in settings_rows(config)
                 if is_inference_key(k))


def resolve_experiment(spec: ExperimentSpec) -> tuple[Variant, ...]:
    """The grid's variants, base first: configs resolved, decode-only variants given the
    base's run. Raises FdInputError for a bad config key or value, a variant that overrides
    nothing, a noise variant that changes more than train.seed, a bad `tracks` or
    `baselines`."""
    from baselines.constant import parse_baselines

    where = _where(spec.path)
    specs = (spec.base, *spec.variants)
    configs = {v.name: _resolved_config(v, where) for v in specs}
    by_name = {v.name: v for v in specs}
    base = spec.base
    out = []
    for v in specs:
        cfg = configs[v.name]
        if v.model == Method.DETECTOR.value:
            parse_baselines(",".join(v.baselines))
        elif "baselines" in v.declared:
            raise FdInputError(f"{where}: variant {v.name}: baselines are for detector models")
        needs: list[str] = []
        if v.model == TRAJECTRON:
            src = by_name.get(v.tracks) if v.tracks else None
            if src is None or src.model != Method.DETECTOR.value:
                raise FdInputError(f"{where}: variant {v.name}: a trajectron variant needs "
                                   "tracks = \"NAME\" of a detector variant")
            needs.append(src.name)
        elif v.tracks is not None:
            raise FdInputError(f"{where}: variant {v.name}: tracks is for trajectron models")
        run = v.name
        if v is not base:
            same = (v.model == base.model and cfg == configs[base.name] and v.k == base.k
                    and v.baselines == base.baselines and v.tracks == base.tracks)
            if same or not (v.declared - {"retrain"}):
                raise FdInputError(f"{where}: variant {v.name} overrides nothing (its settings "
                                   f"equal the base's)")
            if v.model == base.model and not v.retrain and \
                    training_settings(v.model, cfg) == training_settings(base.model,
                                                                         configs[base.name]):
                run = base.name
                needs.insert(0, base.name)
        role = "base" if v is base else "noise" if v.name == spec.noise else "variant"
        if role == "noise":
            a, b = dict(settings_rows(cfg)), dict(settings_rows(configs[base.name]))
            diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
            if v.model != base.model or diff != ["train.seed"]:
                raise FdInputError(f"{where}: experiment.noise {v.name}: the noise variant must "
                                   f"differ from the base in train.seed only (differs in "
                                   f"{', '.join(diff) or 'nothing'})")
        inference = _inference_overrides(cfg) if v.model in FUTUREDET_MODELS else ()
        out.append(Variant(spec=v, role=role, config=cfg, run=run, inference=inference,
                           needs=tuple(needs)))
    return tuple(out)


def select(variants: Sequence[Variant], only: Sequence[str]) -> tuple[Variant, ...]:
    """The variants named in `only` (all when empty) and those they read, in grid order."""
    by_name = {v.name: v for v in variants}
    for n in only:
        if n not in by_name:
            raise FdInputError(f"--only {n}: no such variant (known: {', '.join(by_name)})")
    keep: set[str] = set()

    def add(n: str) -> None:
        if n not in keep:
            keep.add(n)
            for d in by_name[n].needs:
                add(d)

    for n in only or by_name:
        add(n)
    return tuple(v for v in variants if v.name in keep)


def _dependency_order(variants: Sequence[Variant]) -> tuple[Variant, ...]:
    """Grid order, each variant after the variants it reads."""
    by_name = {v.name: v for v in variants}
    out: list[Variant] = []

    def visit(v: Variant) -> None:
        if v not in out:
            for d in v.needs:
                visit(by_name[d])
            out.append(v)

    for v in variants:
        visit(v)
    return tuple(out)


# --- stage keys and state ------------------------------------------------------------------


def _key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class _Grid:
    """The stages of a resolved grid in out folder E, with their expected keys computed from
    the recorded state (None where an upstream stage is not done)."""

    spec: ExperimentSpec
    variants: tuple[Variant, ...]
    out: Path
    max_steps: int | None
    state: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.by_name = {v.name: v for v in self.variants}
        folder = self.out / "state"
        if folder.is_dir():
            for p in sorted(folder.glob("*.json")):
                try:
                    rec = json.loads(p.read_text())
                except (OSError, ValueError):
                    continue  # unreadable: the stage is redone
                if isinstance(rec, dict):
                    self.state[p.stem] = rec

    def run_dir(self, v: Variant) -> Path:
        return self.out / "runs" / v.run

    def done(self, stage: str, key: str | None, *outputs: Path) -> bool:
        rec = self.state.get(stage)
        return key is not None and rec is not None and rec.get("key") == key and \
            all(Path(p).exists() for p in outputs)

    def current_stage(self, stage: str, key: str | None, out: Path, what: str,
                      echo: Callable[[str], None]) -> bool:
        """Whether `stage` is done with `key` and its output `out` (said with `what`)."""
        if self.done(stage, key, out):
            echo(f"  {what}: {out}")
            return True
        return False

    def mark(self, stage: str, key: str, **info: Any) -> None:
        rec = {"key": key, **info}
        write_json_atomic(rec, self.out / "state" / f"{stage}.json")
        self.state[stage] = rec

    # expected keys
    def train_key(self, owner: Variant) -> str:
        return _key({"model": owner.model,
                     "settings": training_settings(owner.model, owner.config),
                     "max_steps": self.max_steps})

    def trained(self, v: Variant) -> dict | None:
        """The train state of v's run when current."""
        owner = self.by_name[v.run]
        from pipeline.checkpoints import CHECKPOINT

        if self.done(f"train-{owner.name}", self.train_key(owner), self.run_dir(v) / CHECKPOINT):
            return self.state[f"train-{owner.name}"]
        return None

    def infer_key(self, v: Variant) -> str | None:
        t = self.trained(v)
        if t is None:
            return None
        extra: dict[str, Any] = {}
        if v.model == TRAJECTRON:
            tk = self.track_key(self.by_name[v.spec.tracks])
            if tk is None or not self.done(f"track-{v.spec.tracks}", tk,
                                           self.tracks_path(self.by_name[v.spec.tracks])):
                return None
            extra = {"tracks": tk, "k": v.spec.k}
        return _key({"train": t["key"], "steps": t.get("steps"), "config": v.config,
                     "split": self.spec.split, "method": v.name, **extra})

    def track_key(self, det: Variant) -> str | None:
        ik = self.infer_key(det)
        if ik is None or not self.done(f"infer-{det.name}", ik, self.output(det)):
            return None
        return _key({"detections": ik, "split": self.spec.split})

    def final_key(self, v: Variant) -> str | None:
        """The key of the stage whose table is evaluated (baselines for detectors)."""
        ik = self.infer_key(v)
        if v.model != Method.DETECTOR.value or ik is None:
            return ik
        if not self.done(f"infer-{v.name}", ik, self.output(v)):
            return None
        return _key({"detections": ik, "baselines": list(v.spec.baselines),
                     "split": self.spec.split})

    def final_stage(self, v: Variant) -> str:
        return f"baselines-{v.name}" if v.model == Method.DETECTOR.value else f"infer-{v.name}"

    def output(self, v: Variant) -> Path:
        return self.out / v.kind / f"{v.name}.parquet"

    def final_output(self, v: Variant) -> Path:
        if v.model == Method.DETECTOR.value:
            return self.out / "predictions" / f"{v.name}-baselines.parquet"
        return self.output(v)

    def tracks_path(self, det: Variant) -> Path:
        return self.out / "tracks" / f"{det.name}+track.parquet"

    def current(self) -> list[tuple[Variant, str]]:
        """(variant, final key) of every variant whose evaluated table is current."""
        out = []
        for v in self.variants:
            k = self.final_key(v)
            if self.done(self.final_stage(v), k, self.final_output(v)):
                out.append((v, k))
        return out

    def evaluate_key(self, current: list[tuple[Variant, str]]) -> str | None:
        if not current:
            return None
        settings = {"inputs": sorted((str(self.final_output(v).name), k) for v, k in current),
                    "split": self.spec.split, "classes": list(self.spec.classes),
                    "ks": list(KS)}
        if self.spec.max_range_m is not None:  # absent: the keys of grids run before it
            settings["max_range_m"] = self.spec.max_range_m
        return _key(settings)


# --- running ---------------------------------------------------------------------------------


def _workspace_sha(data: Path) -> str:
    ws = Workspace(Path(data))
    ws.require_dataset()
    return hashlib.sha256((Path(data) / PREPARE_CONFIG).read_bytes()).hexdigest()


def experiment_record(spec: ExperimentSpec, variants: Sequence[Variant], data: Path,
                      max_steps: int | None) -> dict:
    """E/experiment.json: the TOML as given and the grid it resolves to."""
    return {"experiment": spec.name, "file": spec.path, "toml": spec.text,
            "toml_sha256": hashlib.sha256(spec.text.encode()).hexdigest(),
            "data": str(Path(data).resolve()), "workspace_sha256": _workspace_sha(data),
            "max_steps": max_steps, "smoke": max_steps is not None,
            "split": spec.split, "classes": list(spec.classes), "ks": list(KS),
            "tables": list(spec.tables), "noise": spec.noise, "max_range_m": spec.max_range_m,
            "variants": [{"name": v.name, "role": v.role, "model": v.model, "run": v.run,
                          "decode_only": not v.trains, "evaluated": list(v.evaluated),
                          "baselines": list(v.spec.baselines) if v.model == "detector" else None,
                          "tracks": v.spec.tracks, "k": v.spec.k if v.model == TRAJECTRON
                          else None, "inference_overrides": list(v.inference),
                          "config": v.config} for v in variants]}


def _read_run_config(run: Path, model: str) -> dict:
    record = read_json(run / "config.json", "run config")
    if model == TRAJECTRON:
        from trajectron.config import config_from_json, config_to_json

        return config_to_json(config_from_json(record, str(run / "config.json")))
    from futuredet.infer import read_run_config

    return futuredet_json(read_run_config(run / "config.json"))


def _check_runs(grid: _Grid, chosen: Sequence[Variant]) -> None:
    """Before anything is written: a run folder trained with other settings than its variant
    now declares, or past --max-steps, is an FdInputError."""
    from pipeline.checkpoints import CHECKPOINT

    for v in chosen:
        if not v.trains:
            continue
        run = grid.run_dir(v)
        if not (run / CHECKPOINT).is_file() or grid.trained(v) is not None:
            continue
        old = training_settings(v.model, _read_run_config(run, v.model))
        new = training_settings(v.model, v.config)
        diff = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
        if diff:
            k = diff[0]
            raise FdInputError(f"variant {v.name} changed since {run} was trained ({k}: "
                               f"{old.get(k)} → {new.get(k)}); remove {run} to retrain it or "
                               "give another --out")
        if grid.max_steps is not None:
            steps = _position(run)["global_step"]
            if steps > grid.max_steps:
                raise FdInputError(f"{run} is trained to step {steps}, past --max-steps "
                                   f"{grid.max_steps}: a smoke run needs its own --out")


def _position(run: Path) -> dict[str, int]:
    import torch

    from pipeline.checkpoints import CHECKPOINT, load_checkpoint, training_position

    ckpt = run / CHECKPOINT
    return training_position(load_checkpoint(ckpt, torch.device("cpu")), ckpt)


@dataclass(frozen=True)
class ExperimentResult:
    out: Path
    stages_run: tuple[str, ...]  # the stages that ran (empty: the grid was complete)
    report: Path | None


def run_experiment(spec: ExperimentSpec, data: Path, out: Path, *, only: Sequence[str] = (),
                   max_steps: int | None = None, progress: bool = True,
                   echo: Callable[[str], None] = print) -> ExperimentResult:
    """Train, infer, evaluate and report the grid `spec` on workspace `data` into `out`
    (module doc). `only`: these variants (and what they read); `max_steps`: every run stops
    at this many optimizer steps (a smoke run; recorded in E/experiment.json and in the train
    stages' keys, so a longer run later resumes the runs and redoes what follows). Raises
    FdInputError before writing anything for a bad grid, workspace or run folder; Ctrl-C
    during training checkpoints the run and raises KeyboardInterrupt."""
    out = Path(out)
    variants = resolve_experiment(spec)
    chosen = select(variants, only)
    record = experiment_record(spec, variants, data, max_steps)
    old = read_json(out / RECORD, "experiment record") if (out / RECORD).is_file() else None
    if isinstance(old, dict) and old.get("workspace_sha256") not in (None,
                                                                     record["workspace_sha256"]):
        raise FdInputError(f"{out} holds an experiment on another workspace ({old.get('data')}); "
                           "give another --out")
    grid = _Grid(spec, variants, out, max_steps)
    _check_runs(grid, chosen)
    if old != record:
        write_json_atomic(record, out / RECORD)
    ran: list[str] = []
    chosen = _dependency_order(chosen)
    for i, v in enumerate(chosen, 1):
        echo(f"[{i}/{len(chosen)}] {v.name} ({v.role}, {v.model}"
             + ("" if v.trains else f", decode-only: run of {v.run}") + ")")
        ran += _variant_stages(grid, v, data, progress, echo)
    ran += _evaluate(grid, data, echo)
    report = out / "report.md"
    ran += _report(grid, report, echo)
    return ExperimentResult(out=out, stages_run=tuple(ran),
                            report=report if report.exists() else None)


def _variant_stages(grid: _Grid, v: Variant, data: Path, progress: bool,
                    echo: Callable[[str], None]) -> list[str]:
    ran = []
    owner = grid.by_name[v.run]
    if v.trains:
        ran += _train(grid, owner, data, progress, echo)
    elif grid.trained(v) is None:
        raise FdInputError(f"variant {v.name}: the run of {v.run} is not trained")
    if v.model == TRAJECTRON:
        ran += _track(grid, grid.by_name[v.spec.tracks], data, echo)
    ran += _infer(grid, v, data, echo)
    if v.model == Method.DETECTOR.value:
        ran += _baselines(grid, v, data, echo)
    return ran


def _train(grid: _Grid, v: Variant, data: Path, progress: bool,
           echo: Callable[[str], None]) -> list[str]:
    from pipeline.checkpoints import CHECKPOINT
    from pipeline.methods import training_record

    run = grid.run_dir(v)
    stage, key = f"train-{v.name}", grid.train_key(v)
    if grid.done(stage, key, run / CHECKPOINT):
        echo(f"  trained: {grid.state[stage].get('steps')} steps")
        return []
    resume = (run / CHECKPOINT).is_file()
    echo(f"  train → {run}" + (" (resuming)" if resume else "")
         + (f", --max-steps {grid.max_steps}" if grid.max_steps is not None else ""))
    if v.model == TRAJECTRON:
        from trajectron.config import config_from_json
        from trajectron.train import train as train_trajectron

        r = train_trajectron(None if resume else config_from_json(v.config), data, run,
                             resume=resume, max_steps=grid.max_steps, progress=progress)
    else:
        from futuredet.config import config_from_json
        from futuredet.train import train

        r = train(None if resume else config_from_json(v.config), data, run, resume=resume,
                  max_steps=grid.max_steps, progress=progress)
    if r.interrupted:
        raise KeyboardInterrupt
    steps, wall = training_record(run)
    grid.mark(stage, key, steps=steps, wall_s=wall, max_steps=grid.max_steps)
    echo(f"  trained: {steps} steps")
    return [stage]


def _methods(grid: _Grid, v: Variant, names: Sequence[str], *, producer: str, kind: str,
             output: Path, config: Any, source: Path | None = None,
             source_method: str | None = None, run: Path | None = None) -> None:
    record_methods(grid.out, names, producer=producer, kind=kind, output=output, config=config,
                   source=source, source_method=source_method, run=run,
                   experiment=grid.spec.name, variant=v.name, role=v.role)


def _infer(grid: _Grid, v: Variant, data: Path, echo: Callable[[str], None]) -> list[str]:
    stage, key, out = f"infer-{v.name}", grid.infer_key(v), grid.output(v)
    if grid.current_stage(stage, key, out, "inferred", echo):
        return []
    run = grid.run_dir(v)
    split = grid.spec.split
    if v.model == TRAJECTRON:
        from trajectron.infer import infer as infer_trajectron

        det = grid.by_name[v.spec.tracks]
        r = infer_trajectron(run, data, grid.tracks_path(det), out, split=split, method=v.name,
                             k=v.spec.k)
        _methods(grid, v, [v.name], producer="experiment infer --tracks", kind="predictions",
                 output=out, config={**r.config, "infer": {"k": r.hypotheses}},
                 source=grid.tracks_path(det), source_method=f"{det.name}+track", run=run)
    else:
        from futuredet.infer import infer

        r = infer(run, data, out, split=split, method=v.name, overrides=v.inference,
                  progress=False)
        # the run's config with the variant's inference keys
        if read_settings(v.model, r.config) != read_settings(v.model, v.config):
            raise FdInputError(f"variant {v.name}: {run} does not hold its settings")
        _methods(grid, v, [v.name], producer="experiment infer", kind=v.kind, output=out,
                 config=r.config, run=run)
    grid.mark(stage, key)
    echo(f"  inferred → {out}")
    return [stage]


def _baselines(grid: _Grid, v: Variant, data: Path, echo: Callable[[str], None]) -> list[str]:
    from baselines.constant import BaselineConfig, parse_baselines, write_baselines

    stage, key, out = f"baselines-{v.name}", grid.final_key(v), grid.final_output(v)
    if grid.current_stage(stage, key, out, "forecast", echo):
        return []
    det = grid.output(v)
    config = BaselineConfig()
    _, preds = write_baselines(data, str(det), parse_baselines(",".join(v.spec.baselines)),
                               out=out, split=grid.spec.split, config=config)
    _methods(grid, v, preds.column("method").unique().to_pylist() or list(v.evaluated),
             producer="experiment run-baselines", kind="predictions", output=out,
             config={"baselines": list(v.spec.baselines), "split": grid.spec.split,
                     **to_jsonable(config)},
             source=det, source_method=v.name)
    grid.mark(stage, key)
    echo(f"  forecast ({', '.join(v.spec.baselines)}) → {out}")
    return [stage]


def _track(grid: _Grid, det: Variant, data: Path, echo: Callable[[str], None]) -> list[str]:
    from baselines.tracking import TrackerConfig, write_tracks

    stage, key, out = f"track-{det.name}", grid.track_key(det), grid.tracks_path(det)
    if key is None:
        raise FdInputError(f"tracks of {det.name}: its detections are not inferred yet")
    if grid.current_stage(stage, key, out, "tracked", echo):
        return []
    cfg = TrackerConfig()
    write_tracks(data, str(grid.output(det)), out=out, split=grid.spec.split,
                 method=f"{det.name}+track", config=cfg)
    _methods(grid, det, [f"{det.name}+track"], producer="experiment track", kind="tracks",
             output=out, config={"tracker": cfg, "oracle": False, "split": grid.spec.split},
             source=grid.output(det), source_method=det.name)
    grid.mark(stage, key)
    echo(f"  tracked → {out}")
    return [stage]


def _evaluate(grid: _Grid, data: Path, echo: Callable[[str], None]) -> list[str]:
    import pyarrow as pa

    from pipeline.evaluate import evaluate_workspace
    from pipeline.evaluate.predictions import read_predictions
    from pipeline.schemas import listed_sample_tokens, with_covered_samples

    current = grid.current()
    key = grid.evaluate_key(current)
    out = grid.out / "eval"
    if key is None:
        echo("evaluate: nothing inferred yet")
        return []
    if grid.done("evaluate", key, out / "metrics.parquet"):
        echo(f"evaluated: {len(current)} variant(s) in {out}")
        return []
    tables = [read_predictions(grid.final_output(v)) for v, _ in current]
    covered = {t for tab in tables for t in listed_sample_tokens(tab)}
    table = with_covered_samples(pa.concat_tables(
        [t.replace_schema_metadata(None) for t in tables], promote_options="default"), covered)
    echo(f"evaluate {len(current)} variant(s), K = {', '.join(map(str, KS))} → {out}")
    evaluate_workspace(data, table, split=grid.spec.split, classes=grid.spec.classes, ks=KS,
                       max_range_m=grid.spec.max_range_m, out=out)
    grid.mark("evaluate", key, methods=sorted(m for v, _ in current for m in v.evaluated))
    return ["evaluate"]


def _report(grid: _Grid, path: Path, echo: Callable[[str], None]) -> list[str]:
    ev = grid.state.get("evaluate")
    if ev is None or not (grid.out / "eval" / "metrics.parquet").is_file():
        return []
    base = grid.variants[0]
    noise = next((v for v in grid.variants if v.role == "noise"), None)
    key = _key({"evaluate": ev["key"], "tables": list(grid.spec.tables),
                "classes": list(grid.spec.classes), "max_steps": grid.max_steps,
                "base": base.evaluated[0], "noise": noise.evaluated[0] if noise else None,
                "name": grid.spec.name})
    if grid.done("report", key, path):
        echo(f"report: {path}")
        return []
    write_bytes_atomic(report_text(grid, ev["methods"]).encode(), path)
    grid.mark("report", key)
    echo(f"report → {path}")
    return ["report"]


def report_text(grid: _Grid, evaluated: Sequence[str]) -> str:
    """E/report.md: the experiment's tables over E's metrics and method settings."""
    from reports.render import ReportTable, report_table

    spec = grid.spec
    base = grid.variants[0]
    noise = next((v for v in grid.variants if v.role == "noise"), None)
    lines = [f"# Experiment {spec.name}", "",
             (f"`{_where(spec.path)}`: {len(grid.variants)} variant(s), {len(evaluated)} "
             f"method(s) evaluated on split `{spec.split}`, K = 1 and 5 "
             "(`E/experiment.json` holds the resolved grid)."), ""]
    if grid.max_steps is not None:
        lines += [(f"**Smoke run**: every run stopped at `--max-steps {grid.max_steps}`; "
                  "these numbers do not measure the declared schedule."), ""]
    missing = [m for v in grid.variants for m in v.evaluated if m not in evaluated]
    if missing:
        lines += [f"Not evaluated yet: {', '.join(missing)}.", ""]
    if noise is not None:
        lines += [(f"Noise: `{noise.name}` is the base trained with another seed; a difference "
                  "to the base smaller than theirs is listed under *Within noise*."), ""]
    for table in spec.tables:
        for cls in spec.classes:
            for k in (KS if table == "breakdown" else (1,)):
                head = f"## {table} — {cls}" + (f", K={k}" if table == "breakdown" else "")
                try:
                    body = report_table(ReportTable(table), workspace=grid.out, k=k, cls=cls,
                                        base=base.evaluated[0] if table == "ablation" else None,
                                        noise=(noise.evaluated[0] if noise else None)
                                        if table == "ablation" else None)
                except FdInputError as exc:
                    body = f"_not available: {exc}_\n"
                lines += [head, "", body]
    return "\n".join(lines).rstrip() + "\n"


# --- status ----------------------------------------------------------------------------------


def experiment_status(spec: ExperimentSpec, out: Path) -> list[dict[str, str]]:
    """Per variant: trained (steps / planned, or the run it shares), inferred and evaluated
    (yes / no / stale: done for other settings). Reads E only; writes nothing."""
    from pipeline.checkpoints import CHECKPOINT

    out = Path(out)
    variants = resolve_experiment(spec)
    record = read_json(out / RECORD, "experiment record") if (out / RECORD).is_file() else {}
    max_steps = record.get("max_steps") if isinstance(record, dict) else None
    grid = _Grid(spec, variants, out, max_steps)
    ev = grid.state.get("evaluate", {})
    current = grid.current()
    evaluated = {v.name for v, _ in current}
    ev_key = grid.evaluate_key(current)
    rows = []
    for v in variants:
        owner = grid.by_name[v.run]
        run = grid.run_dir(v)
        if not v.trains:
            trained = f"run of {v.run}"
        elif (run / CHECKPOINT).is_file():
            pos = _position(run)
            total = _planned_steps(v, record.get("data") if isinstance(record, dict) else None,
                                   max_steps)
            trained = f"{pos['global_step']}/{total if total is not None else '?'}" \
                + (" done" if grid.trained(owner) is not None else "")
        else:
            trained = "no"
        final = grid.final_stage(v)
        if v.name in evaluated:
            inferred = "yes"
        elif final in grid.state:
            inferred = "stale"
        else:
            inferred = "no"
        is_eval = v.name in evaluated and ev.get("key") == ev_key and \
            all(m in ev.get("methods", []) for m in v.evaluated)
        rows.append({"variant": v.name, "role": v.role, "model": v.model, "trained": trained,
                     "inferred": inferred, "evaluated": "yes" if is_eval else "no"})
    return rows


def _planned_steps(v: Variant, data: str | None, max_steps: int | None) -> int | None:
    """epochs × ceil(train samples / batch size) of a futuredet-family run (capped by
    --max-steps); None where it cannot be known without loading the data (trajectron)."""
    if v.model == TRAJECTRON or data is None or not Path(data).is_dir():
        return None
    import pyarrow.compute as pc

    cfg = v.config
    try:
        split = Workspace(Path(data)).read("samples", columns=["split"]).column("split")
    except FdInputError:
        return None
    n = pc.sum(pc.equal(split, cfg["data"]["train_split"])).as_py() or 0
    total = cfg["train"]["epochs"] * math.ceil(n / cfg["train"]["batch_size"])
    return min(total, max_steps) if max_steps is not None else total


__all__ = ["INFERENCE_KEYS", "ExperimentResult", "ExperimentSpec", "Variant", "VariantSpec",
           "experiment_status", "load_experiment", "parse_experiment", "resolve_experiment",
           "run_experiment", "select"]
