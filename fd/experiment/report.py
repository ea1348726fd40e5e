"""E/report.md: the tables the experiment's TOML names, over E's metrics and settings."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.classes import KS
from pipeline.errors import FdInputError

if TYPE_CHECKING:
    from fd.experiment.plan import Grid


def report_text(grid: Grid, evaluated: Sequence[str]) -> str:
    """E/report.md: the experiment's tables over E's metrics and method settings."""
    from reports.render import ReportTable, report_table

    spec = grid.spec
    base = grid.variants[0]
    seeds = grid.seeded()
    lines = [f"# Experiment {spec.name}", "",
             (f"`{Path(spec.path).name}`: {len(grid.variants)} variant(s), {len(evaluated)} "
             f"method(s) evaluated on split `{spec.split}`, K = 1 and 5 "
             "(`E/experiment.json` holds the resolved grid)."), ""]
    if grid.max_steps is not None:
        lines += [(f"**Smoke run**: every run stopped at `--max-steps {grid.max_steps}`; "
                  "these numbers do not measure the declared schedule."), ""]
    missing = [m for v in grid.variants for m in v.evaluated if m not in evaluated]
    if missing:
        lines += [f"Not evaluated yet: {', '.join(missing)}.", ""]
    if seeds:
        groups = {}
        for v in grid.variants:
            groups.setdefault(v.group_name, []).append(v)
        lines += [("Seeds: " + "; ".join(
            f"`{g}` {', '.join(str(v.seed) for v in vs)}" for g, vs in groups.items()
            if len(vs) > 1) + ". The results and ablation tables show one row per group: the "
            "mean over its seeds (± their sd in results) and the two-level 95 % bootstrap "
            "interval (seeds, then clusters; `seed_metrics`, `seed_differences` in "
            "`fd query -w E`); the breakdown lists each seed's method."), ""]
    for table in spec.tables:
        for cls in spec.classes:
            for k in (KS if table == "breakdown" else (1,)):
                head = f"## {table} — {cls}" + (f", K={k}" if table == "breakdown" else "")
                try:
                    body = report_table(ReportTable(table), workspace=grid.out, k=k, cls=cls,
                                        base=base.group_of(base.evaluated[0])
                                        if table == "ablation" else None,
                                        seeds=seeds and table != "breakdown")
                except FdInputError as exc:
                    body = f"_not available: {exc}_\n"
                lines += [head, "", body]
    return "\n".join(lines).rstrip() + "\n"


