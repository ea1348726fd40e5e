"""The `methods` and `method_settings` tables: which command, input, run and settings produced
each method of a workspace's detections / predictions / tracks.

Every command that writes a method records it with `record_methods` in the workspace it was
given (`--data W`): one row per method in W/methods/<method>.parquet (METHODS) and its
resolved config flattened into (method, key, value) rows in W/method_settings/<method>.parquet
(METHOD_SETTINGS). One file per method, each written atomically, so rerunning a command
replaces that method's rows and two methods never share a file. `fd query` sees both tables:

    SELECT s.value AS rank, m.value FROM metrics m JOIN method_settings s USING (method)
    WHERE s.key = 'decode.rank' AND m.metric = 'AP_f' AND m.subclass = 'mean' …

The stage functions record their own rows (`write_simdet`, `write_baselines`, `write_tracks`,
`futuredet.infer.infer`, `trajectron.infer.infer`: a `Provenance` says where and under which
labels), so the CLI, the demo, the experiment and the Python API get the same rows from one
code path. `source_method` names the input table's method; `simulated` is derived from the
lineage: true for the simulated detector and for every method whose source's row is.

Keys are the config's dotted paths (`decode.rank`, `model.warp_modes`, `train.seed`); values
are text as `--set` takes them (`settings_rows`). The settings file is written before the
methods row, so a methods row always has its settings.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from pipeline import __version__
from pipeline.errors import FdInputError
from pipeline.io import check_writable_dir, read_table, to_jsonable, write_parquet_atomic
from pipeline.schemas import check_method_name

METHODS_DIR = "methods"
SETTINGS_DIR = "method_settings"
KINDS = ("detections", "predictions", "tracks")
ROLES = ("base", "variant", "noise")  # fd experiment: the grid's base, a variant, the noise run

_str = pa.string()
METHODS = pa.schema([
    ("method", _str),
    ("producer", _str),  # the command: infer, run-baselines, detect --simulated, import, track, …
    ("kind", _str),  # detections | predictions | tracks
    ("output", _str),  # the table file written
    ("source", _str),  # the detections / tracks file it was computed from (NULL: none)
    ("source_method", _str),  # that input's method (NULL: none)
    ("run", _str),  # the training run folder (NULL: no training)
    ("config_json", _str),  # the resolved config (inference overrides applied), JSON
    ("fd_version", _str),
    ("train_steps", pa.int64()),  # optimizer steps of the run's checkpoint (NULL: no run)
    ("train_wall_s", pa.float64()),  # the run's training time, from its train_log (NULL: no run)
    ("experiment", _str),  # fd experiment: the experiment's name (NULL: a plain command)
    ("variant", _str),  # fd experiment: the variant that produced it
    ("role", _str),  # fd experiment: base | variant | noise
    ("simulated", pa.bool_()),  # rests on simulated detections anywhere in its lineage (†)
])
METHOD_SETTINGS = pa.schema([("method", _str), ("key", _str), ("value", _str)])


def setting_text(value: Any) -> str | None:
    """A JSON config value as `--set` text: true/false, numbers as JSON writes them, strings
    as they are, lists comma-joined (`1,2,2`); None stays None."""
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        return ",".join("" if v is None else str(setting_text(v)) for v in value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return json.dumps(value)


def settings_rows(config: dict[str, Any], prefix: str = "") -> list[tuple[str, str | None]]:
    """A config record (nested JSON objects) → sorted (dotted key, value text) pairs; the
    record's `config_version` is not a setting and is left out."""
    out: list[tuple[str, str | None]] = []
    for k, v in config.items():
        if not prefix and k == "config_version":
            continue
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += settings_rows(v, key + ".")
        else:
            out.append((key, setting_text(v)))
    return sorted(out)


def training_record(run: Path) -> tuple[int | None, float | None]:
    """(optimizer steps of RUN/checkpoints/last.pt, training seconds) of a run folder; the
    seconds are the train_log's `wall_s` summed over the processes that trained it (each
    restarts `wall_s`; up to each one's last logged row). (None, None) without a checkpoint."""
    from pipeline.checkpoints import (
        CHECKPOINT,
        TRAIN_LOG_FILE,
        load_checkpoint,
        training_position,  # torch: only where there was training
    )

    ckpt = Path(run) / CHECKPOINT
    if not ckpt.is_file():
        return None, None
    import torch

    steps = training_position(load_checkpoint(ckpt, torch.device("cpu")), ckpt)["global_step"]
    log = Path(run) / TRAIN_LOG_FILE
    if not log.is_file():
        return steps, None
    wall = read_table(log, "train log", columns=["wall_s"]).column("wall_s").to_pylist()
    total, last = 0.0, 0.0
    for w in [w for w in wall if w is not None]:
        if w < last:  # a resumed process: its clock restarted
            total += last
        last = w
    return steps, total + last


def methods_recorder(workspace: Path) -> Callable[..., list[Path]]:
    """`record_methods` bound to `workspace`, once its methods folders are known writable
    (checked before a command writes its output; creates nothing)."""
    for sub in (METHODS_DIR, SETTINGS_DIR):
        check_writable_dir(Path(workspace) / sub)
    return functools.partial(record_methods, workspace)


@dataclass(frozen=True)
class Provenance:
    """Where a stage function records the methods rows of the table it writes: `root`'s
    methods/ (None: the stage's own workspace), with fd experiment's labels (`prefix` before
    the producer, experiment / variant / role)."""

    root: Path | None = None
    prefix: str = ""
    experiment: str | None = None
    variant: str | None = None
    role: str | None = None
    # fd experiment's seeds: the training seed of a run of a seeded group, and each method's
    # group (`futuredet@s1+cv` → `futuredet+cv`), recorded as the settings experiment.seed /
    # experiment.group (none for a group of one seed: its rows stay as they were)
    seed: int | None = None
    groups: tuple[tuple[str, str], ...] = ()

    def recorder(self, workspace: Path) -> Callable[..., list[Path]]:
        """`record_methods` bound to the root and labels, its folders checked writable now
        (before the stage writes its table; creates nothing)."""
        root = Path(self.root if self.root is not None else workspace)
        methods_recorder(root)

        def record(methods: Sequence[str], *, producer: str, **kw: Any) -> list[Path]:
            labels = {"producer": self.prefix + producer, "experiment": self.experiment,
                      "variant": self.variant, "role": self.role}
            if self.seed is None:
                return record_methods(root, methods, **labels, **kw)
            group = dict(self.groups)
            return [p for m in methods for p in record_methods(
                root, [m], **labels, **kw, extra_settings=(
                    ("experiment.group", group.get(m, m)), ("experiment.seed", str(self.seed))))]
        return record


def table_method(table: pa.Table, path: Path | str) -> str:
    """The method a table's rows name (its single `method`; the file stem when empty)."""
    names = table.column("method").unique().to_pylist() if "method" in table.column_names \
        else []
    return str(names[0]) if len(names) == 1 else Path(path).stem


def source_simulated(workspace: Path, source_method: str | None,
                     source: Path | str | None) -> bool:
    """Whether the input rests on simulated detections: its methods row says so, or (a table
    from outside the workspace's records) the JSON record beside it does."""
    if source_method is not None:
        row = Path(workspace) / METHODS_DIR / f"{source_method}.parquet"
        if row.is_file():
            t = read_table(row, "methods row")
            if "simulated" in t.column_names and t.num_rows:
                return bool(t.column("simulated")[0].as_py())
    if source is not None and Path(source).with_suffix(".json").is_file():
        try:
            rec = json.loads(Path(source).with_suffix(".json").read_text())
        except (OSError, ValueError):
            return False
        return isinstance(rec, dict) and rec.get("simulated") is True
    return False


def record_methods(workspace: Path, methods: Sequence[str], *, producer: str, kind: str,
                   output: Path, config: Any, source: Path | str | None = None,
                   source_method: str | None = None, run: Path | None = None,
                   experiment: str | None = None, variant: str | None = None,
                   role: str | None = None, simulated: bool = False,
                   extra_settings: Sequence[tuple[str, str]] = ()) -> list[Path]:
    """Write the methods row and settings rows of each of `methods` (all written by one
    command, with one resolved `config`: a dataclass or JSON object) into `workspace`.

    Everything is checked before the first file is written (names, kind, role, a config that
    is a JSON object, writable folders). `run`: the training run folder, whose steps and wall
    time are recorded (`training_record`). `simulated`: the method is the simulated detector;
    otherwise it is derived from the source (`source_simulated`). `extra_settings`: (key,
    value) rows added to the config's (fd experiment's seed labels). Returns the methods files
    written."""
    names = [check_method_name(m) for m in dict.fromkeys(methods)]
    if kind not in KINDS:
        raise FdInputError(f"methods: kind {kind!r} is not one of {', '.join(KINDS)}")
    if role is not None and role not in ROLES:
        raise FdInputError(f"methods: role {role!r} is not one of {', '.join(ROLES)}")
    record = to_jsonable(config)
    if not isinstance(record, dict):
        raise FdInputError("methods: the config must be a JSON object")
    config_json = json.dumps(record, sort_keys=True)
    pairs = sorted(settings_rows(record) + list(extra_settings))
    root = Path(workspace)
    for sub in (METHODS_DIR, SETTINGS_DIR):
        check_writable_dir(root / sub)
    steps, wall = training_record(run) if run is not None else (None, None)
    simulated = simulated or source_simulated(root, source_method, source)
    written = []
    for name in names:
        settings = pa.table({"method": [name] * len(pairs), "key": [k for k, _ in pairs],
                             "value": [v for _, v in pairs]}, schema=METHOD_SETTINGS)
        row = {"method": name, "producer": producer, "kind": kind, "output": str(output),
               "source": None if source is None else str(source), "source_method": source_method,
               "run": None if run is None else str(run), "config_json": config_json,
               "fd_version": __version__, "train_steps": steps, "train_wall_s": wall,
               "experiment": experiment, "variant": variant, "role": role,
               "simulated": simulated}
        write_parquet_atomic(settings, root / SETTINGS_DIR / f"{name}.parquet")
        path = root / METHODS_DIR / f"{name}.parquet"
        write_parquet_atomic(pa.Table.from_pylist([row], schema=METHODS), path)
        written.append(path)
    return written
