"""What a Slurm job asks for: `SlurmResources`, read from an experiment TOML's
`[executor.slurm]` table (defaults, then a sub-table per model family where they differ) and
the command line's options, which override both.

    [executor.slurm]                 # every stage
    partition = "gpu"
    account = "lab"
    cpus = 8                         # --cpus-per-task (and OMP_NUM_THREADS)
    mem = "32G"
    time = "04:00:00"
    extra = ["--qos=normal"]         # more #SBATCH lines, each an sbatch option
    [executor.slurm.futuredet]       # this family's train / infer stages
    gpus = 8                         # train: torchrun --nproc-per-node=8
    time = "2-00:00:00"

GPUs go to training only: an infer stage asks for at most one, the others (baselines, track,
evaluate, report) for none.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from fd.executors.graph import Job
from pipeline.errors import FdInputError

FAMILIES = ("detector", "futuredet", "faf", "trajectron")
KEYS = ("partition", "account", "gpus", "cpus", "mem", "time", "extra")
GPUS_MAX = 64
CPUS_MAX = 1024
_WORD = re.compile(r"^[A-Za-z0-9_.,-]{1,100}$")  # partition / account: one sbatch word
_MEM = re.compile(r"^[1-9][0-9]{0,8}[KMGT]?$")  # sbatch --mem (default unit: megabytes)
_TIME = re.compile(r"^([0-9]{1,3}-)?[0-9]{1,6}(:[0-5][0-9]){0,2}$")  # [D-]H[:MM[:SS]] / minutes
_EXTRA = re.compile(r"^--[A-Za-z][A-Za-z0-9-]*(=[^\n\r]*)?$")


@dataclass(frozen=True)
class SlurmResources:
    """One job's request: partition / account (None: the cluster's default), GPUs on its node,
    CPUs per task, memory (sbatch's units: 8G, 500M), time limit ([D-]HH:MM:SS), extra
    `#SBATCH` options."""

    partition: str | None = None
    account: str | None = None
    gpus: int = 0
    cpus: int = 1
    mem: str | None = None
    time: str | None = None
    extra: tuple[str, ...] = ()


@dataclass(frozen=True)
class SlurmSpec:
    """The resources of a grid: `default` for every job, `families[f]` the keys a model
    family overrides (only those), `options` the command line's (overriding both)."""

    default: SlurmResources = SlurmResources()
    families: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)

    def for_job(self, job: Job) -> SlurmResources:
        r = replace(self.default, **dict(self.families.get(job.family or "", {})))
        opts = dict(self.options)
        extra = tuple(opts.pop("extra", ()))
        r = replace(r, **opts, extra=r.extra + extra)
        cap = r.gpus if job.kind == "train" else min(r.gpus, 1) if job.kind == "infer" else 0
        return replace(r, gpus=cap)


def _value(key: str, v: Any, where: str, name: str | None = None) -> Any:
    """One checked value of `key` (FdInputError naming `where` and `name`, default key)."""
    where = f"{where}{name or key}: "
    if key in ("gpus", "cpus"):
        lo, hi = (0, GPUS_MAX) if key == "gpus" else (1, CPUS_MAX)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise FdInputError(f"{where}expected an integer in {lo}..{hi}, got {v!r}")
        return v
    if key == "extra":
        if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
            raise FdInputError(f"{where}expected a list of sbatch options")
        for x in v:
            if not _EXTRA.match(x):
                raise FdInputError(f"{where}{x!r} is not one sbatch option "
                                   "(--name or --name=value, one line)")
        return tuple(v)
    pattern, what = {"partition": (_WORD, "a partition name"), "account": (_WORD, "an account"),
                     "mem": (_MEM, "memory such as 8G or 500M"),
                     "time": (_TIME, "a time such as 04:00:00 or 2-00:00:00")}[key]
    if not isinstance(v, str) or not pattern.match(v):
        raise FdInputError(f"{where}expected {what}, got {v!r}")
    return v


def _keys(table: Mapping[str, Any], where: str, nested: bool) -> dict[str, Any]:
    out = {}
    for k, v in table.items():
        if nested and k in FAMILIES:
            continue
        if k not in KEYS:
            known = ", ".join(KEYS + (FAMILIES if nested else ()))
            raise FdInputError(f"{where}unknown key {k!r} (known: {known})")
        out[k] = _value(k, v, where)
    return out


def parse_slurm_table(table: Any, where: str = "[executor.slurm] ") -> SlurmSpec:
    """An `[executor.slurm]` table (parsed TOML: a dict) → SlurmSpec. Raises FdInputError
    (one line starting with `where`) for an unknown key or family or a bad value."""
    if not isinstance(table, Mapping):
        raise FdInputError(f"{where}must be a table")
    default = SlurmResources(**_keys(table, where, nested=True))
    families = {}
    for f in FAMILIES:
        if f in table:
            sub = table[f]
            if not isinstance(sub, Mapping):
                raise FdInputError(f"{where}{f} must be a table of resources")
            families[f] = _keys(sub, f"{where.rstrip('] ')}.{f}] ", nested=False)
    return SlurmSpec(default=default, families=families)


def parse_executor_table(value: Any, where: str) -> SlurmSpec:
    """An experiment TOML's `[executor]` value ({} when absent) → the SlurmSpec of its
    `[executor.slurm]` table. FdInputError (one line starting with `where`) for a bad one."""
    if not isinstance(value, Mapping):
        raise FdInputError(f"{where}: [executor] must hold a table [executor.slurm]")
    bad = sorted(set(value) - {"slurm"})
    if bad:
        raise FdInputError(f"{where}: unknown key executor.{bad[0]} (known: executor.slurm)")
    return parse_slurm_table(value.get("slurm", {}), f"{where}: [executor.slurm] ")


def with_options(spec: SlurmSpec, **options: Any) -> SlurmSpec:
    """`spec` with the command line's resource options (None: not given) checked and set."""
    unknown = set(options) - set(KEYS)
    if unknown:
        raise FdInputError(f"unknown resource option {min(unknown)!r}")
    given = {k: _value(k, v, "--", "sbatch" if k == "extra" else k)
             for k, v in options.items() if v is not None and v != () and v != []}
    return replace(spec, options=given)
