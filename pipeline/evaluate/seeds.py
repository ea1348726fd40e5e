"""Metrics over training seeds (docs/metric.md "Seeds"): the methods of one group (one
configuration trained with several seeds: `futuredet@s0`, `futuredet@s1`, … of group
`futuredet`) summarised as mean ± sd over their seeds, with a two-level bootstrap interval
that covers both sources of noise, and the paired differences between groups.

Two-level bootstrap: resample b draws the group's n seeds with replacement (n draws), then
takes the evaluation's cluster resample b of each drawn seed's metric: the group's value
at b is the mean over the drawn seeds of their values at b. Every method shares the cluster
resamples, and groups with the same seeds share the seed draws, so a decode-only variant
and its base (one network per seed) stay paired by seed and a difference of groups is paired
in both levels. The seed draws come from their own generator (the evaluation's seed, stream
1): the cluster weights, and so every metrics row, are those of the evaluation without seeds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pyarrow as pa

from pipeline.evaluate.config import BootstrapConfig
from pipeline.evaluate.resample import interval
from pipeline.schemas import SEED_DIFFERENCES, SEED_METRICS

SEED_STREAM = 1  # the seed draws' generator: np.random.default_rng([seed, SEED_STREAM])


def seed_draws(seed_sets: Sequence[tuple[int, ...]], cfg: BootstrapConfig
               ) -> dict[tuple[int, ...], np.ndarray]:
    """Per distinct seed tuple (n seeds): (B, n) int64 indices into it, drawn with
    replacement (one seed: all 0). Same config → same draws."""
    rng = np.random.default_rng([cfg.seed, SEED_STREAM])
    out = {}
    for s in sorted(set(seed_sets)):
        out[s] = np.zeros((cfg.resamples, 1), np.int64) if len(s) == 1 else \
            rng.integers(0, len(s), (cfg.resamples, len(s)))
    return out


def two_level(values: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """(B,) group values: values (n, B) of its n seeds on the cluster resamples, draws (B, n)
    seed indices; resample b is the mean of values[draws[b, j], b] over j."""
    return np.take_along_axis(values.T, draws, axis=1).mean(axis=1)


def _key(r: dict) -> tuple:
    return (r["class"], r["subclass"], r["metric"], r["k"], r["threshold_m"])


def _ci(v: np.ndarray | None, level: float) -> tuple:
    return (None, None, None) if v is None else interval(v, level)


def seed_tables(rows: Sequence[dict], groups: Mapping[str, tuple[str, int]],
                values: Mapping[tuple, np.ndarray] | None = None,
                cfg: BootstrapConfig | None = None) -> tuple[pa.Table, pa.Table]:
    """(seed_metrics, seed_differences) of the metrics `rows` (schemas.METRICS dicts).

    groups: method → (group, seed) for every method of a group (a method not named is left
    out); values: the evaluation's cluster resamples, (method, class, subclass, metric, k,
    threshold_m) → (B,) (`Bootstrap.values`; None: no intervals). Differences: every ordered
    pair of groups, the threshold-averaged rows both have, with the two-level interval."""
    members: dict[str, list[tuple[int, str]]] = {}
    for m, (g, s) in groups.items():
        members.setdefault(g, []).append((int(s), m))
    members = {g: sorted(ms) for g, ms in sorted(members.items())}
    point = {(r["method"],) + _key(r): r["value"] for r in rows}
    keys = list(dict.fromkeys(_key(r) for r in rows if r["method"] in groups))
    draws = seed_draws([tuple(s for s, _ in ms) for ms in members.values()], cfg) \
        if values is not None and cfg is not None else {}
    out, res, mean = [], {}, {}
    for g, ms in members.items():
        seeds = tuple(s for s, _ in ms)
        for key in keys:
            if not any((m,) + key in point for _, m in ms):
                continue
            vals = [point.get((m,) + key) for _, m in ms]
            ok = all(v is not None for v in vals)
            mean[(g,) + key] = v = float(np.mean(vals)) if ok else None
            sd = float(np.std(vals, ddof=1)) if ok and len(vals) > 1 else None
            boot = [values.get((m,) + key) for _, m in ms] if draws else []
            r = two_level(np.stack(boot), draws[seeds]) if v is not None and boot and \
                all(b is not None for b in boot) else None
            if key[-1] is None:
                res[(g,) + key] = r
            lo, hi, se = _ci(r, cfg.level) if cfg is not None else (None, None, None)
            out.append(dict(zip(SEED_METRICS.names, (g, *key, len(ms), v, sd, lo, hi, se))))
    diffs = []
    for (a, *key), va in mean.items():
        if key[-1] is not None:
            continue
        for b in members:
            if b == a or (b, *key) not in mean:
                continue
            vb = mean[(b, *key)]
            d = None if va is None or vb is None else va - vb
            ra, rb = res.get((a, *key)), res.get((b, *key))
            lo, hi, se = (None, None, None) if d is None or ra is None or rb is None else \
                interval(ra - rb, cfg.level)
            diffs.append({"method": a, "versus": b, "class": key[0], "subclass": key[1],
                          "metric": key[2], "k": key[3], "value": d, "ci_low": lo,
                          "ci_high": hi, "se": se})
    return (pa.Table.from_pylist(out, schema=SEED_METRICS),
            pa.Table.from_pylist(diffs, schema=SEED_DIFFERENCES))
