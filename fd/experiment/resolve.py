"""Resolving a parsed experiment (pure): every variant's config, the run it infers with
(a decode-only variant infers with the base's: its settings differ in inference keys only)
and the variants it reads."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from fd.experiment.spec import ExperimentSpec, VariantSpec
from fd.families import DETECTIONS, Family, family
from pipeline.errors import FdInputError


def _where(path: str) -> str:
    return Path(path).name


SEED_MARK = "@s"  # a seeded group's member: <group>@s<seed> (run, method and stage names)


@dataclass(frozen=True)
class Variant:
    """A resolved row of the grid: one training seed of a declared variant (its group)."""

    spec: VariantSpec
    role: str  # base | variant
    config: dict  # the resolved config record (config_to_json)
    run: str  # the variant whose training run it infers with (itself, or the base)
    inference: tuple[str, ...] = ()  # key=value of every inference key (families with decode keys)
    needs: tuple[str, ...] = ()  # variants whose outputs it reads (run owner, tracks source)
    group: str = ""  # the declared variant (its name; "": the same as `name`)
    seed: int | None = None  # its train.seed when the group gives `seeds` (None: not given)
    seeded: bool = False  # one of ≥ 2 seeds of its group (named <group>@s<seed>)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def group_name(self) -> str:
        return self.group or self.name

    def group_of(self, method: str) -> str:
        """The group method of one of its methods (`futuredet@s1+cv` → `futuredet+cv`)."""
        return self.group_name + method.removeprefix(self.name)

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
    """The grid's variants, base first, each group's seeds in order (`expand_seeds`):
    configs resolved, decode-only variants given the base's run. Raises FdInputError for a
    bad config key or value, a variant that overrides nothing, a bad `tracks` or
    `baselines`, seeds on a variant that trains nothing or unlike its tracks source's."""
    return expand_seeds(spec, _resolve_groups(spec))


def _resolve_groups(spec: ExperimentSpec) -> tuple[Variant, ...]:
    """The declared variants resolved (no seeds applied)."""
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
        role = "base" if v is base else "variant"
        out.append(Variant(spec=v, role=role, config=cfg, run=run,
                           inference=fam.inference_overrides(cfg),
                           needs=tuple(needs)))
    return tuple(out)


def _group_seeds(groups: Sequence[Variant], spec: ExperimentSpec, where: str
                 ) -> dict[str, tuple[int, ...] | None]:
    """Each group's seeds: its own `seeds`, else [experiment] seeds for a group that trains;
    a decode-only group has its run owner's (declaring any is an error); a trajectron group
    of a seeded tracks source has the source's (others are an error)."""
    by_name = {g.name: g for g in groups}
    out: dict[str, tuple[int, ...] | None] = {}

    def seeds(g: Variant) -> tuple[int, ...] | None:
        if g.name in out:
            return out[g.name]
        own = g.spec.seeds
        if not g.trains:
            if own is not None:
                raise FdInputError(f"{where}: variant {g.name} trains nothing (it infers with "
                                   f"the run of {g.run}): it has {g.run}'s seeds; remove its "
                                   "seeds")
            own = seeds(by_name[g.run])
        elif own is None:
            own = spec.seeds
        if g.family.reads_tracks:
            src = seeds(by_name[g.spec.tracks])
            if src is not None and len(src) > 1:
                if own is not None and own != src:
                    raise FdInputError(f"{where}: variant {g.name}: seeds {list(own)} differ "
                                       f"from those of its tracks source {g.spec.tracks} "
                                       f"({list(src)}): each seed tracks that seed's detections")
                own = src
        out[g.name] = own
        return own

    for g in groups:
        seeds(g)
    return out


def expand_seeds(spec: ExperimentSpec, groups: Sequence[Variant]) -> tuple[Variant, ...]:
    """One Variant per group and seed: train.seed = the seed; a group of ≥ 2 seeds names its
    members <group>@s<seed> (its run, stages and methods), reading the members of the same
    seed of the groups it needs; a group without seeds (or one) keeps its name."""
    where = _where(spec.path)
    seeds = _group_seeds(groups, spec, where)
    multi = {g.name for g in groups if seeds[g.name] is not None and len(seeds[g.name]) > 1}
    out = []
    for g in groups:
        if seeds[g.name] is None:
            out.append(g)
            continue
        for s in seeds[g.name]:
            def member(n: str, s: int = s) -> str:
                return f"{n}{SEED_MARK}{s}" if n in multi else n
            v = replace(g.spec, name=member(g.name),
                        overrides=g.spec.overrides + (f"train.seed={s}",),
                        tracks=g.spec.tracks and member(g.spec.tracks))
            cfg = _resolved_config(v, where)
            out.append(Variant(spec=v, role=g.role, config=cfg, run=member(g.run),
                               inference=g.family.inference_overrides(cfg),
                               needs=tuple(member(n) for n in g.needs), group=g.name, seed=s,
                               seeded=g.name in multi))
    return tuple(out)


def select(variants: Sequence[Variant], only: Sequence[str]) -> tuple[Variant, ...]:
    """The variants named in `only` (all when empty; a seeded group's name: all its seeds)
    and those they read, in grid order."""
    by_name = {v.name: v for v in variants}
    members: dict[str, list[str]] = {}
    for v in variants:
        members.setdefault(v.group_name, []).append(v.name)
    only = [m for n in only for m in (members.get(n, [n]) if n not in by_name else [n])]
    for n in only:
        if n not in by_name:
            raise FdInputError(f"--only {n}: no such variant (known: {', '.join(members)})")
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

