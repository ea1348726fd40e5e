"""Resolving a parsed experiment (pure): every variant's config, the run it infers with
(a decode-only variant infers with the base's: its settings differ in inference keys only)
and the variants it reads."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fd.experiment.spec import ExperimentSpec, VariantSpec
from fd.families import DETECTIONS, Family, family
from pipeline.errors import FdInputError
from pipeline.methods import settings_rows


def _where(path: str) -> str:
    return Path(path).name


@dataclass(frozen=True)
class Variant:
    """A resolved row of the grid."""

    spec: VariantSpec
    role: str  # base | variant | noise
    config: dict  # the resolved config record (config_to_json)
    run: str  # the variant whose training run it infers with (itself, or the base)
    inference: tuple[str, ...] = ()  # key=value of every inference key (families with decode keys)
    needs: tuple[str, ...] = ()  # variants whose outputs it reads (run owner, tracks source)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def model(self) -> str:
        return self.spec.model

    @property
    def family(self) -> Family:
        return family(self.model)

    @property
    def detects(self) -> bool:
        """Its inference writes detections (forecast by baselines, tracked for trajectron)."""
        return self.family.output == DETECTIONS

    @property
    def trains(self) -> bool:
        return self.run == self.name

    @property
    def kind(self) -> str:
        """The table its inference writes."""
        return self.family.output

    @property
    def evaluated(self) -> tuple[str, ...]:
        """The methods it contributes to the evaluation."""
        if self.detects:
            return tuple(f"{self.name}+{b}" for b in self.spec.baselines)
        return (self.name,)


def _resolved_config(v: VariantSpec, where: str) -> dict:
    """The config record a variant trains / infers with (bad keys: FdInputError)."""
    try:
        return family(v.model).make_config(v.preset, v.overrides)
    except FdInputError as exc:
        raise FdInputError(f"{where}: variant {v.name}: "
                           f"{str(exc).removeprefix('--set: ')}") from None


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
        fam = family(v.model)
        if fam.output == DETECTIONS:
            parse_baselines(",".join(v.baselines))
        elif "baselines" in v.declared:
            raise FdInputError(f"{where}: variant {v.name}: baselines are for detector models")
        needs: list[str] = []
        if fam.reads_tracks:
            src = by_name.get(v.tracks) if v.tracks else None
            if src is None or family(src.model).output != DETECTIONS:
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
                    fam.training_settings(cfg) == fam.training_settings(configs[base.name]):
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
        out.append(Variant(spec=v, role=role, config=cfg, run=run,
                           inference=fam.inference_overrides(cfg),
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


def dependency_order(variants: Sequence[Variant]) -> tuple[Variant, ...]:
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

