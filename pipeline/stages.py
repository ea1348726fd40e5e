"""One stage mechanism for `fd demo`, `fd experiment` and the Python API.

A stage has a name, a resolved config (a JSON object that includes the keys of the stages it
reads) and outputs. Its key is `stage_key(config)`: the SHA-256 of the config's canonical
JSON, so a changed setting or a changed input changes the key of the stage and of every stage
below it. The state of a folder is one record per stage in `<state>/<name>.json`:

    <name>.running.json   {"key", "config"}            written before the stage runs
    <name>.json           {"key", "config", **info}    written after its outputs are

Both are written atomically, the outputs too (`pipeline.io`). A stage is *done* when its
record holds its key and its outputs exist; it is *owned* when a record (done or running)
holds its key, i.e. whatever is at its outputs was begun by this very configuration (a run
killed with -9 between an output and its record is owned and simply runs again). Anything
else at an output is *foreign*: written for another configuration, or by something that
recorded no key (an older fd, another command). `StageState.check` turns a foreign output
into one line naming what changed, so nothing is ever reused silently.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.errors import FdInputError
from pipeline.io import to_jsonable, write_json_atomic

RUNNING = ".running"


def records_here() -> bool:
    """Whether this process writes stage records: any process outside torchrun, rank 0 inside
    (every rank of a multi-GPU training runs the stage; two writers of one record race)."""
    return int(os.environ.get("RANK", "0")) == 0


def stage_key(config: Any) -> str:
    """SHA-256 (hex) of `config`'s canonical JSON (sorted keys; non-JSON values as str)."""
    return hashlib.sha256(json.dumps(to_jsonable(config), sort_keys=True,
                                     default=str).encode()).hexdigest()


@dataclass(frozen=True)
class Stage:
    """One stage as planned: `key` is None while a stage it reads is not done."""

    name: str
    config: Any
    outputs: tuple[Path, ...] = ()
    key: str | None = None

    @classmethod
    def of(cls, name: str, config: Any, outputs: Sequence[Path] = (),
           ready: bool = True) -> Stage:
        """The stage with its key derived from `config` (None when not `ready`)."""
        return cls(name, config, tuple(Path(p) for p in outputs),
                   stage_key(config) if ready else None)


def _read(path: Path) -> dict | None:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # unreadable: as if absent, the stage is redone
    return rec if isinstance(rec, dict) and isinstance(rec.get("key"), str) else None


class StageState:
    """The stage records of one folder (`folder`/<name>.json); reads them once."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.records: dict[str, dict] = {}
        self.running: dict[str, dict] = {}
        if self.folder.is_dir():
            for p in sorted(self.folder.glob("*.json")):
                rec = _read(p)
                if rec is None:
                    continue
                if p.stem.endswith(RUNNING):
                    self.running[p.stem.removesuffix(RUNNING)] = rec
                else:
                    self.records[p.stem] = rec

    def get(self, name: str) -> dict | None:
        """The done record of stage `name` (None: never finished)."""
        return self.records.get(name)

    def done(self, stage: Stage) -> bool:
        """Its key is recorded as finished and every output exists."""
        rec = self.records.get(stage.name)
        return stage.key is not None and rec is not None and rec["key"] == stage.key and \
            all(p.exists() for p in stage.outputs)

    def owned(self, stage: Stage) -> bool:
        """A record (finished or begun) holds its key: its outputs are this config's."""
        return stage.key is not None and any(
            r.get(stage.name, {}).get("key") == stage.key for r in (self.records, self.running))

    def foreign(self, stage: Stage) -> str | None:
        """Why what is at the stage's outputs is not its own (None: nothing foreign)."""
        present = [p for p in stage.outputs if p.exists()]
        if self.owned(stage):
            return None
        rec = self.records.get(stage.name) or self.running.get(stage.name)
        if rec is not None:
            return f"{stage.name} was run with other settings ({_diff(rec.get('config'), stage.config)})"
        if present:
            return f"{present[0]} was written by a run that recorded no stage key"
        return None

    def check(self, stages: Sequence[Stage], what: str) -> None:
        """FdInputError (one line) at the first stage whose outputs are foreign."""
        for s in stages:
            why = self.foreign(s)
            if why is not None:
                raise FdInputError(f"{what}: {why}; give another --out or remove it")

    def begin(self, stage: Stage) -> None:
        write_json_atomic({"key": stage.key, "config": stage.config},
                          self.folder / f"{stage.name}{RUNNING}.json")
        self.running[stage.name] = {"key": stage.key, "config": stage.config}

    def finish(self, stage: Stage, **info: Any) -> dict:
        """Record `stage` done (its outputs are written); returns the record."""
        rec = {"key": stage.key, "config": to_jsonable(stage.config), **info}
        write_json_atomic(rec, self.folder / f"{stage.name}.json")
        self.records[stage.name] = rec
        (self.folder / f"{stage.name}{RUNNING}.json").unlink(missing_ok=True)
        self.running.pop(stage.name, None)
        return rec

    def run(self, stage: Stage, fn: Callable[[], dict | None]) -> bool:
        """Run `fn` unless `stage` is done; record it (with the dict `fn` returns). Returns
        whether it ran. The caller has `check`ed for foreign outputs first. Outside rank 0 of a
        torchrun group (`records_here`) `fn` runs and nothing is recorded."""
        if stage.key is None:
            raise FdInputError(f"stage {stage.name}: a stage it reads is not done")
        if self.done(stage):
            return False
        if not records_here():
            fn()
            return True
        self.begin(stage)
        info = fn() or {}
        self.finish(stage, **info)
        return True


def _diff(old: Any, new: Any, prefix: str = "") -> str:
    """The first setting that differs between two config records, as `key: old → new`."""
    old, new = to_jsonable(old), to_jsonable(new)
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(old.keys() | new.keys()):
            if old.get(k) != new.get(k):
                return _diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return "same settings, another input"
    return f"{prefix.rstrip('.') or 'config'}: {old} → {new}"
