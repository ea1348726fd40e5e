"""The grid's stages (`pipeline.stages`): names, outputs and keys, and `plan`.

Stages, in dependency order per variant: `train-<owner>` (a variant that trains), `track-<det>`
(a variant that forecasts tracks: fd track of its detector variant's detections),
`infer-<variant>`, `baselines-<variant>` (a variant whose inference writes detections), then
`evaluate` (one evaluation of every current final table) and `report`. A stage's config holds
the keys of the stages it reads, so a change upstream (a decode setting, a longer
--max-steps) changes the key of exactly the stages below it. The output names are defined
here only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fd.experiment.resolve import Variant, dependency_order, resolve_experiment, select
from fd.experiment.spec import ExperimentSpec
from pipeline.classes import KS
from pipeline.stages import Stage, StageState

STATE_DIR = "state"
RECORD = "experiment.json"
EVAL_DIR = "eval"
REPORT = "report.md"
CHECKPOINT = "checkpoints/last.pt"  # pipeline.checkpoints.CHECKPOINT (that module loads torch)


@dataclass(frozen=True)
class PlannedStage:
    """One stage of `plan`: `needs` are the stages whose outputs it reads; `done`: its key is
    current and its outputs exist."""

    name: str
    kind: str  # train | infer | baselines | track | evaluate | report
    family: str | None
    variant: str | None
    needs: tuple[str, ...]
    done: bool
    outputs: tuple[Path, ...]


class Grid:
    """A resolved grid in out folder E: its stages' outputs and their keys, computed from the
    recorded state (`refresh` rereads it)."""

    def __init__(self, spec: ExperimentSpec, variants: Sequence[Variant], out: Path,
                 max_steps: int | None) -> None:
        self.spec, self.variants, self.out, self.max_steps = spec, tuple(variants), Path(out), \
            max_steps
        self.by_name = {v.name: v for v in self.variants}
        self.state = StageState(self.out / STATE_DIR)

    # outputs
    def run_dir(self, v: Variant) -> Path:
        return self.out / "runs" / v.run

    def output(self, v: Variant) -> Path:
        return self.out / v.kind / f"{v.name}.parquet"

    def final_output(self, v: Variant) -> Path:
        """The table of `v` that is evaluated (its baselines' forecasts for a detector)."""
        if v.detects:
            return self.out / "predictions" / f"{v.name}-baselines.parquet"
        return self.output(v)

    @staticmethod
    def tracks_method(det: Variant) -> str:
        return f"{det.name}+track"

    def tracks_path(self, det: Variant) -> Path:
        return self.out / "tracks" / f"{self.tracks_method(det)}.parquet"

    def final_stage(self, v: Variant) -> str:
        return f"baselines-{v.name}" if v.detects else f"infer-{v.name}"

    # stages with their keys
    def train(self, v: Variant) -> Stage:
        """The train stage of the run `v` infers with."""
        owner = self.by_name[v.run]
        return Stage.of(f"train-{owner.name}",
                        {"model": owner.model,
                         "settings": owner.family.training_settings(owner.config),
                         "max_steps": self.max_steps}, [self.run_dir(owner) / CHECKPOINT])

    def trained(self, v: Variant) -> dict | None:
        """The train record of v's run when current."""
        t = self.train(v)
        return self.state.get(t.name) if self.state.done(t) else None

    def infer(self, v: Variant) -> Stage:
        t = self.trained(v)
        cfg = {"train": t and t["key"], "steps": t and t.get("steps"), "config": v.config,
               "split": self.spec.split, "method": v.name}
        ready = t is not None
        if v.family.reads_tracks:
            tr = self.track(self.by_name[v.spec.tracks])
            ready = ready and self.state.done(tr)
            cfg |= {"tracks": tr.key, "k": v.spec.k}
        return Stage.of(f"infer-{v.name}", cfg, [self.output(v)], ready)

    def _after_infer(self, name: str, det: Variant, extra: dict, out: Path) -> Stage:
        i = self.infer(det)
        return Stage.of(name, {"detections": i.key, **extra, "split": self.spec.split}, [out],
                        self.state.done(i))

    def track(self, det: Variant) -> Stage:
        return self._after_infer(f"track-{det.name}", det, {}, self.tracks_path(det))

    def baselines(self, v: Variant) -> Stage:
        return self._after_infer(f"baselines-{v.name}", v,
                                 {"baselines": list(v.spec.baselines)}, self.final_output(v))

    def final(self, v: Variant) -> Stage:
        return self.baselines(v) if v.detects else self.infer(v)

    def current(self) -> list[tuple[Variant, str]]:
        """(variant, final key) of every variant whose evaluated table is current."""
        return [(v, s.key) for v in self.variants if self.state.done(s := self.final(v))]

    def evaluate(self, current: list[tuple[Variant, str]] | None = None) -> Stage:
        current = self.current() if current is None else current
        cfg = {"inputs": sorted((self.final_output(v).name, k) for v, k in current),
               "split": self.spec.split, "classes": list(self.spec.classes), "ks": list(KS)}
        if self.spec.max_range_m is not None:  # absent: the keys of grids run before it
            cfg["max_range_m"] = self.spec.max_range_m
        cfg["bootstrap"] = self.spec.bootstrap  # new with the intervals: older grids re-evaluate
        groups = self.seed_groups(current)
        if groups:  # only a grid with seeds: the keys of grids without stay as they were
            cfg["seed_groups"] = sorted((m, g, s) for m, (g, s) in groups.items())
        return Stage.of("evaluate", cfg, [self.out / EVAL_DIR / "metrics.parquet"],
                        bool(current))

    def seeded(self) -> bool:
        """Some group of the grid has ≥ 2 seeds."""
        return any(v.seeded for v in self.variants)

    def seed_groups(self, current: list[tuple[Variant, str]]) -> dict[str, tuple[str, int]]:
        """method → (group method, seed) of every evaluated method of a grid with seeds (a
        group without seeds: itself, its train.seed); {} for a grid without."""
        if not self.seeded():
            return {}
        return {m: (v.group_of(m), v.seed if v.seed is not None else
                    int(v.config.get("train", {}).get("seed", 0)))
                for v, _ in current for m in v.evaluated}

    def report(self) -> Stage:
        ev = self.state.get("evaluate")
        base = self.variants[0]
        # "noise": the removed noise role's slot, None, so older grids keep their report key
        cfg = {"evaluate": ev and ev["key"], "tables": list(self.spec.tables),
               "classes": list(self.spec.classes), "max_steps": self.max_steps,
               "base": base.group_of(base.evaluated[0]), "noise": None,
               "name": self.spec.name}
        return Stage.of("report", cfg, [self.out / REPORT],
                        ev is not None and (self.out / EVAL_DIR / "metrics.parquet").is_file())

    def stage(self, name: str) -> Stage:
        """The stage called `name` with its key from the current state."""
        if name in ("evaluate", "report"):
            return self.evaluate() if name == "evaluate" else self.report()
        kind, _, vname = name.partition("-")
        v = self.by_name[vname]
        return {"train": self.train, "infer": self.infer, "track": self.track,
                "baselines": self.baselines}[kind](v)


def variant_stages(grid: Grid, v: Variant) -> list[tuple[str, str, tuple[str, ...]]]:
    """(name, kind, needs) of the stages that produce `v`'s evaluated table, in order."""
    out = []
    train = grid.train(v).name
    if v.trains:
        out.append((train, "train", ()))
    infer_needs: tuple[str, ...] = (train,)
    if v.family.reads_tracks:
        det = grid.by_name[v.spec.tracks]
        track = f"track-{det.name}"
        out.append((track, "track", (f"infer-{det.name}",)))
        infer_needs += (track,)
    out.append((f"infer-{v.name}", "infer", infer_needs))
    if v.detects:
        out.append((f"baselines-{v.name}", "baselines", (f"infer-{v.name}",)))
    return out


def planned(grid: Grid, chosen: Sequence[Variant]) -> tuple[PlannedStage, ...]:
    """The PlannedStages of the `chosen` variants (in dependency order), evaluate, report."""
    out: list[PlannedStage] = []
    seen: set[str] = set()
    for v in chosen:
        for name, kind, needs in variant_stages(grid, v):
            if name in seen:
                continue
            seen.add(name)
            s = grid.stage(name)
            owner = grid.by_name[name.partition("-")[2]]
            out.append(PlannedStage(name, kind, owner.model if kind in ("train", "infer")
                                    else None, owner.name, needs, grid.state.done(s),
                                    s.outputs))
    finals = tuple(grid.final_stage(v) for v in chosen)
    for s, kind, needs in ((grid.evaluate(), "evaluate", finals),
                           (grid.report(), "report", ("evaluate",))):
        out.append(PlannedStage(s.name, kind, None, None, needs, grid.state.done(s), s.outputs))
    return tuple(out)


def plan(spec: ExperimentSpec, data: Path, out: Path, *, only: Sequence[str] = (),
         max_steps: int | None = None) -> tuple[PlannedStage, ...]:
    """The stages of grid `spec` on workspace `data` in out folder `out`, in dependency
    order, each marked done or not from E's recorded state. Pure but for reading E/state;
    `only`: these variants and what they read."""
    variants = resolve_experiment(spec)
    grid = Grid(spec, variants, out, max_steps)
    return planned(grid, dependency_order(select(variants, only)))
