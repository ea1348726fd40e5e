"""Metrics over training seeds (`pipeline.evaluate.seeds`): mean ± sd over a group's seeds,
the two-level bootstrap (seeds, then clusters) enumerated exactly on 2 seeds × 2 clusters,
pairing by seed and by cluster, and the metrics rows left as they were."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyarrow as pa
import pytest
from test_bootstrap import duplicated, random_world, rows_by_key, run

from pipeline.errors import FdInputError
from pipeline.evaluate import make_config
from pipeline.evaluate.config import make_bootstrap
from pipeline.evaluate.seeds import seed_draws, two_level
from pipeline.schemas import SEED_DIFFERENCES, SEED_METRICS


def renamed(preds: pa.Table, old: str, new: str) -> pa.Table:
    t = preds.filter(pa.compute.equal(preds["method"], old))
    return t.set_column(0, "method", pa.array([new] * t.num_rows, pa.string()))


def test_two_level_mean_of_the_drawn_seeds_hand_case():
    values = np.array([[1.0, 2.0, 3.0], [5.0, 6.0, 9.0]])  # 2 seeds × 3 cluster resamples
    draws = np.array([[0, 0], [0, 1], [1, 1]])
    assert two_level(values, draws).tolist() == [1.0, 4.0, 9.0]
    cfg = make_bootstrap(500, seed=7)
    d = seed_draws([(0, 1), (3,), (0, 1), (2, 5, 9)], cfg)
    assert sorted(d) == [(0, 1), (2, 5, 9), (3,)]
    assert d[(3,)].shape == (500, 1) and not d[(3,)].any()
    assert d[(0, 1)].shape == (500, 2) and set(np.unique(d[(0, 1)])) == {0, 1}
    assert set(np.unique(d[(2, 5, 9)])) == {0, 1, 2}
    again = seed_draws([(2, 5, 9), (0, 1)], cfg)
    assert all(np.array_equal(d[k], again[k]) for k in again)


@pytest.mark.slow  # 33 s wall at B = 4000 on the loaded 2-core machine (the cluster resamples)
def test_two_seeds_two_clusters_match_the_enumerated_distribution():
    """Group g = methods a (seed 0) and b (seed 1) on 2 scenes. A two-level resample is one
    of 3 cluster outcomes ((2,0), (1,1), (0,2): 1/4, 1/2, 1/4) × one of 4 seed draws ((a,a),
    (a,b), (b,a), (b,b)), each the mean of the drawn seeds' evaluation of the duplicated
    keyframes: every one of the 12 has probability ≥ 1/16 > 2.5 %, so the 95 % interval of
    many resamples is [min, max] of all, and se is the exact distribution's sd."""
    world = random_world(2, seed=11, methods=("a", "b"), classes=("car",))
    groups = {"a": ("g", 0), "b": ("g", 1)}
    res = run(world, make_config(ks=(1,), bootstrap=make_bootstrap(2000, seed=5)),
              seed_groups=groups)
    sm, sd_tab = res.seeds
    assert sm.schema == SEED_METRICS and sd_tab.schema == SEED_DIFFERENCES
    assert sd_tab.num_rows == 0  # one group: nothing to compare
    point = rows_by_key(res.metrics)
    outcomes = {(2, 0): 0.25, (1, 1): 0.5, (0, 2): 0.25}
    evals = {c: rows_by_key(run(duplicated(world, c), make_config(ks=(1,))).metrics)
             for c in outcomes}
    checked = 0
    for r in sm.to_pylist():
        key = (r["class"], r["subclass"], r["metric"], r["k"], r["threshold_m"])
        va, vb = point[("a", *key)]["value"], point[("b", *key)]["value"]
        assert r["method"] == "g" and r["seeds"] == 2
        if va is None or vb is None:
            assert r["value"] is None and r["sd"] is None and r["ci_low"] is None
            continue
        assert r["value"] == (va + vb) / 2 or r["value"] == pytest.approx((va + vb) / 2,
                                                                         abs=1e-15)
        assert r["sd"] == pytest.approx(abs(va - vb) / math.sqrt(2), abs=1e-15)
        if key[2] not in ("AP_det", "AP_f"):
            continue
        vals, prob = [], []
        for c, pc in outcomes.items():
            a, b = evals[c][("a", *key)]["value"], evals[c][("b", *key)]["value"]
            for i, j in itertools.product((a, b), repeat=2):
                vals.append((i + j) / 2)
                prob.append(pc / 4)
        v, p = np.array(vals), np.array(prob)
        assert r["ci_low"] == pytest.approx(v.min(), abs=1e-12), key
        assert r["ci_high"] == pytest.approx(v.max(), abs=1e-12), key
        assert r["se"] == pytest.approx(math.sqrt(float(p @ (v - p @ v) ** 2)), rel=0.08,
                                        abs=1e-9), key
        checked += 1
    assert checked >= 20
    # wider than either seed's cluster interval alone where the seeds differ
    wide = [r for r in sm.to_pylist() if r["metric"] == "AP_f" and r["subclass"] == "all"
            and r["threshold_m"] is None]
    for r in wide:
        key = (r["class"], r["subclass"], r["metric"], r["k"], None)
        a, b = point[("a", *key)], point[("b", *key)]
        assert r["ci_low"] <= min(a["ci_low"], b["ci_low"]) + 1e-12
        assert r["ci_high"] >= max(a["ci_high"], b["ci_high"]) - 1e-12


@pytest.mark.slow  # 30 s wall on the loaded 2-core machine: four evaluations with intervals
def test_groups_of_the_same_seeds_are_paired_by_seed_and_cluster():
    """h = g's two seeds under other names: paired in both levels, h − g is exactly 0 with
    zero width; the metrics rows are those of the evaluation without groups."""
    samples, tracks, boxes, preds = random_world(4, seed=4, methods=("a", "b"))
    both = pa.concat_tables([preds, renamed(preds, "a", "c"), renamed(preds, "b", "d")])
    world = (samples, tracks, boxes, both)
    config = make_config(bootstrap=make_bootstrap(100, seed=2))
    groups = {"a": ("g", 0), "b": ("g", 1), "c": ("h", 0), "d": ("h", 1)}
    res = run(world, config, seed_groups=groups)
    plain = run(world, config)
    assert res.metrics.equals(plain.metrics) and res.differences.equals(plain.differences)
    d = [r for r in res.seeds[1].to_pylist() if r["metric"] in ("AP_det", "AP_f")]
    assert d and {(r["method"], r["versus"]) for r in d} == {("g", "h"), ("h", "g")}
    assert all(r["value"] == 0.0 and r["ci_low"] == 0.0 and r["ci_high"] == 0.0
               and r["se"] == 0.0 for r in d if r["value"] is not None)
    g = [r for r in res.seeds[0].to_pylist() if r["method"] == "g" and r["metric"] == "AP_f"
         and r["subclass"] == "all" and r["threshold_m"] is None]
    assert g and all(r["ci_high"] - r["ci_low"] > 0.01 for r in g)
    # the same seed: the same tables; another seed: other intervals, the same means
    again = run(world, config, seed_groups=groups)
    assert again.seeds[0].equals(res.seeds[0]) and again.seeds[1].equals(res.seeds[1])
    other = run(world, make_config(bootstrap=make_bootstrap(100, seed=3)), seed_groups=groups)
    assert other.seeds[0]["value"].equals(res.seeds[0]["value"])
    assert not other.seeds[0]["ci_low"].equals(res.seeds[0]["ci_low"])


def test_groups_without_bootstrap_mean_and_sd_only():
    world = random_world(3, seed=9, methods=("a", "b", "c"))
    res = run(world, make_config(), seed_groups={"a": ("g", 0), "b": ("g", 1), "c": ("c", 0)})
    rows = res.seeds[0].to_pylist()
    assert rows and all(r["ci_low"] is None and r["se"] is None for r in rows)
    one = [r for r in rows if r["method"] == "c"]
    assert one and all(r["seeds"] == 1 and r["sd"] is None for r in one)
    m = rows_by_key(res.metrics)
    for r in one:
        assert r["value"] == m[("c", r["class"], r["subclass"], r["metric"], r["k"],
                                r["threshold_m"])]["value"]
    diffs = res.seeds[1].to_pylist()
    assert diffs and all(r["ci_low"] is None for r in diffs)


def test_a_group_naming_an_unknown_method_is_an_error():
    world = random_world(2, seed=1, methods=("a",))
    with pytest.raises(FdInputError, match="not evaluated: zz"):
        run(world, make_config(), seed_groups={"a": ("g", 0), "zz": ("g", 1)})
