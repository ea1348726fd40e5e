"""Evaluator tests: hand-computable AP, identity fixtures, forecasting thresholds, top-K,
subclass assignment, profiles, input validation, CLI, property tests."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from evaluate_fixtures import (
    Obj,
    Pred,
    as_prediction,
    gt_tables,
    line,
    predictions_table,
    samples_table,
)
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from pipeline.classes import KS
from pipeline.errors import FdInputError
from pipeline.evaluate import (
    GroundTruth,
    Samples,
    average_precision,
    evaluate,
    evaluate_workspace,
    load_hypotheses,
    make_config,
    write_matches,
)
from pipeline.evaluate.matching import greedy_match, padded
from pipeline.geometry import bev_iou, boxes_overlap
from pipeline.io import read_table, write_parquet_atomic
from pipeline.schemas import DETECTIONS, MATCHES, METRICS


def world(objs, n_samples=None, **kw):
    n = n_samples or (max(o.sample for o in objs) + 1)
    tr, bx = gt_tables(objs)
    return GroundTruth.from_tables(samples_table(n, **kw), tr, bx)


def run(objs, preds, *, profile="paper", ks=(1,), classes=("car",), horizon=6, n_samples=None,
        allow_subset=True, max_range_m=None):
    gt = world(objs, n_samples)
    table = preds if isinstance(preds, pa.Table) else predictions_table(preds)
    return evaluate(gt, table, make_config(profile, classes, ks, horizon, max_range_m),
                    split="val", allow_subset=allow_subset)


def ap_formula(points, npos):
    """AP from PR points [(recall, precision)] as nuScenes does, written out by hand."""
    rec = [r for r, _ in points]
    prec = [p for _, p in points]
    total = 0.0
    for i in range(11, 101):
        x = i / 100
        total += max(float(np.interp(x, rec, prec, right=0)) - 0.1, 0.0)
    return total / 90 / 0.9


# four static cars in one sample, far apart
CARS = [Obj(0, f"c{i}", line(10.0 * i - 15, 5.0)) for i in range(4)]


# ----------------------------------------------------------------------------- AP by hand


def test_ap_all_true_positives_is_one():
    res = run(CARS, [as_prediction(o, i, 0.9 - 0.1 * i) for i, o in enumerate(CARS)])
    assert res.value("AP_det") == pytest.approx(1.0, abs=1e-12)
    assert res.value("AP_f") == pytest.approx(1.0, abs=1e-12)


def test_ap_low_scored_false_positive_after_all_true_positives():
    preds = [as_prediction(o, i, 0.9 - 0.1 * i) for i, o in enumerate(CARS)]
    preds.append(Pred(0, 99, line(-30, -25), 0.01))  # far from every GT
    res = run(CARS, preds)
    # PR points (¼,1) (½,1) (¾,1) (1,1) (1,⅘): only recall 1.0 reads the last point
    expected = (89 * 0.9 + (0.8 - 0.1)) / 90 / 0.9
    assert res.value("AP_det", threshold_m=2.0) == pytest.approx(expected, abs=1e-12)
    assert expected == pytest.approx(0.997530864, abs=1e-9)


def test_ap_false_positive_first_and_duplicate():
    objs = CARS[:2]
    preds = [Pred(0, 0, line(-30, -25), 0.95),  # FP, highest score
             as_prediction(objs[0], 1, 0.9),
             as_prediction(objs[0], 2, 0.85),  # duplicate of GT 0 → FP
             as_prediction(objs[1], 3, 0.8)]
    res = run(objs, preds)
    # ranks: FP, TP, FP, TP → PR (0,0) (½,½) (½,⅓) (1,½)
    expected = ap_formula([(0, 0), (0.5, 0.5), (0.5, 1 / 3), (1.0, 0.5)], 2)
    assert res.value("AP_det", threshold_m=0.5) == pytest.approx(expected, abs=1e-12)
    m = res.matches.filter(pc.equal(res.matches["threshold_m"], 0.5)).to_pylist()
    by_id = {r["detection_id"]: r for r in m}
    assert [by_id[i]["tp_det"] for i in range(4)] == [False, True, False, True]
    assert by_id[2]["instance_token"] is None


def test_ap_ties_form_one_operating_point():
    obj = CARS[:1]
    preds = [as_prediction(obj[0], 0, 0.5), Pred(0, 1, line(-30, -25), 0.5)]
    res = run(obj, preds)
    # one point (recall 1, precision ½) whatever the order of the tied rows
    assert res.value("AP_det") == pytest.approx((0.5 - 0.1) / 0.9, abs=1e-12)
    res2 = run(obj, preds[::-1])
    assert res2.value("AP_det") == res.value("AP_det")


def test_average_precision_function_no_gt_and_no_tp():
    assert average_precision(np.array([True]), np.array([1.0]), 0) == 0.0
    assert average_precision(np.array([False, False]), np.array([1.0, 0.5]), 3) == 0.0


def test_threshold_is_strict_and_per_threshold_values():
    obj = [Obj(0, "a", line(10, 0))]
    pred = [Pred(0, 0, line(11.0, 0), 0.9)]  # 1.0 m off at every step
    res = run(obj, pred)
    values = [res.value("AP_det", threshold_m=t) for t in (0.5, 1.0, 2.0, 4.0)]
    assert values == pytest.approx([0.0, 0.0, 1.0, 1.0], abs=1e-12)  # 1.0 is not < 1.0
    assert res.value("AP_det") == pytest.approx(0.5, abs=1e-12)


# ----------------------------------------------------------------------------- identity


def _mixed_world():
    objs = [Obj(0, "st", line(5, 5)),  # static
            Obj(0, "li", line(-10, 0, vx=6.0)),  # linear
            Obj(1, "nl", np.array([[0, 20], [3, 20], [6, 21], [8, 23], [9, 26], [9, 29], [9, 32]],
                                  float), v=(6.0, 0.0)),  # turning → non-linear
            Obj(1, "p1", line(3, -3, vy=1.5), cls="pedestrian", size=(0.6, 0.7)),
            Obj(1, "p2", line(-3, -3), cls="pedestrian", size=(0.6, 0.7))]
    return objs


def test_identity_predictions_score_perfectly():
    objs = _mixed_world()
    preds = [as_prediction(o, i, 1.0 - 0.1 * i) for i, o in enumerate(objs)]
    res = run(objs, preds, classes=("car", "pedestrian"), ks=(1, 5))
    gt_sub = res.summary["ground_truth"]["car"]["positives"]
    assert gt_sub == {"all": 3, "static": 1, "linear": 1, "nonlinear": 1}
    for cls in ("car", "pedestrian"):
        for k in (1, 5):
            assert res.value("AP_det", cls=cls, k=k) == pytest.approx(1.0, abs=1e-12)
            assert res.value("AP_f", cls=cls, k=k) == pytest.approx(1.0, abs=1e-12)
            assert res.value("ADE", cls=cls, k=k) == 0.0
            assert res.value("FDE", cls=cls, k=k) == 0.0
            assert res.value("MR", cls=cls, k=k) == 0.0
    for sc in ("static", "linear", "nonlinear", "mean"):
        assert res.value("AP_f", subclass=sc) == pytest.approx(1.0, abs=1e-12)
    assert res.metrics.schema.equals(METRICS)
    assert res.matches.schema.equals(MATCHES)
    m = res.matches.filter(pc.equal(res.matches["class"], "car")).to_pylist()
    assert all(r["pred_subclass"] == r["gt_subclass"] for r in m)


def test_pedestrian_thresholds_differ_by_profile():
    obj = [Obj(0, "p", line(3, 3), cls="pedestrian", size=(0.6, 0.6), annotations_after=7)]
    pred = [Pred(0, 0, line(3.3, 3), 0.9, cls="pedestrian", size=(0.6, 0.6))]  # 0.3 m off
    paper = run(obj, pred, classes=("pedestrian",))
    ref = run(obj, pred, classes=("pedestrian",), profile="reference")
    # paper: current thresholds 0.125, 0.25, 0.5, 1 → TP at 0.5 and 1 only
    assert paper.value("AP_det", cls="pedestrian") == pytest.approx(0.5, abs=1e-12)
    # reference: 0.5, 1, 2, 4 → TP everywhere; final thresholds 0.25 … 2 → 0.3 m fails 0.25
    assert ref.value("AP_det", cls="pedestrian") == pytest.approx(1.0, abs=1e-12)
    assert ref.value("AP_f", cls="pedestrian") == pytest.approx(0.75, abs=1e-12)


# ----------------------------------------------------------------------------- forecasting


def test_final_step_shift_of_1p5m_fails_only_the_tightest_pair():
    objs = [Obj(0, "a", line(10, 0, vx=4.0)), Obj(0, "b", line(-10, 8))]
    preds = []
    for i, o in enumerate(objs):
        xy = np.array(o.xy, float)
        xy[6, 1] += 1.5
        preds.append(Pred(0, i, xy, 0.9 - 0.1 * i, v=(4.0, 0.0) if i == 0 else (0, 0)))
    res = run(objs, preds)
    assert res.value("AP_det") == pytest.approx(1.0, abs=1e-12)
    per_pair = [res.value("AP_f", threshold_m=t) for t in (0.5, 1.0, 2.0, 4.0)]
    assert per_pair == pytest.approx([0.0, 1.0, 1.0, 1.0], abs=1e-12)
    assert res.value("AP_f") == pytest.approx(0.75, abs=1e-12)
    assert res.value("FDE") == pytest.approx(1.5, abs=1e-12)
    assert res.value("ADE") == pytest.approx(1.5 / 7, abs=1e-12)
    assert res.value("MR") == 0.0
    row = res.metrics.filter(pc.and_(pc.equal(res.metrics["metric"], "AP_f"),
                                     pc.equal(res.metrics["threshold_m"], 0.5))).to_pylist()[0]
    assert row["final_threshold_m"] == 1.0


def test_top_k_counts_only_when_the_right_hypothesis_is_in_the_top_k():
    obj = [Obj(0, "a", line(10, 0, vx=5.0))]
    right = np.array(obj[0].xy)
    wrong = right.copy()
    wrong[1:, 1] += np.arange(1, 7) * 2.0  # 12 m off at the end
    preds = [Pred(0, 7, right if h == 2 else wrong, 0.9, hyp=h, fscore=1.0 - 0.1 * h)
             for h in range(5)]
    res = run(obj, preds, ks=(1, 5))
    assert res.value("AP_det", k=1) == pytest.approx(1.0, abs=1e-12)
    assert res.value("AP_f", k=1) == 0.0
    assert res.value("AP_f", k=5) == pytest.approx(1.0, abs=1e-12)
    assert res.value("FDE", k=1) == pytest.approx(12.0, abs=1e-12)
    assert res.value("MR", k=1) == 1.0 and res.value("MR", k=5) == 0.0
    m5 = res.matches.filter(pc.equal(res.matches["k"], 5)).to_pylist()
    assert {r["hypothesis"] for r in m5} == {2}
    # hypotheses are ranked by forecast score, not by their id: give #2 the best score
    preds2 = [Pred(0, 7, right if h == 2 else wrong, 0.9, hyp=h, fscore=2.0 if h == 2 else 0.5)
              for h in range(5)]
    assert run(obj, preds2).value("AP_f", k=1) == pytest.approx(1.0, abs=1e-12)


def test_reference_topk_gated_choice():
    obj = [Obj(0, "a", line(10, 0, vx=5.0), annotations_after=7)]
    right = np.array(obj[0].xy)
    wrong = right.copy()
    wrong[6, 1] += 3.0
    preds = [Pred(0, 0, right if h == 3 else wrong, 0.9, hyp=h, fscore=1.0 - 0.1 * h)
             for h in range(5)]
    res = run(obj, preds, ks=(1, 5), profile="reference")
    assert res.value("AP_f", k=1) == pytest.approx(0.5, abs=1e-12)  # 3 m: passes 4 and 8
    assert res.value("AP_f", k=5) == pytest.approx(1.0, abs=1e-12)
    # a final error of 1.2 m is outside the 1 m gate: rank 0 stays
    near = right.copy()
    near[6, 1] += 1.2
    preds = [Pred(0, 0, near if h == 3 else wrong, 0.9, hyp=h, fscore=1.0 - 0.1 * h)
             for h in range(5)]
    res = run(obj, preds, ks=(5,), profile="reference")
    assert {r["hypothesis"] for r in res.matches.to_pylist()} == {0}


def test_false_positive_takes_its_own_subclass():
    objs = [Obj(0, "st", line(5, 5)), Obj(0, "li", line(-10, -10, vx=6.0))]
    preds = [as_prediction(o, i, 0.9 - 0.1 * i) for i, o in enumerate(objs)]
    preds.append(Pred(0, 10, line(20, -20), 0.95))  # static FP with the top score
    preds.append(Pred(0, 11, line(-20, 20, vy=-3.0), 0.2))  # linear FP, lowest score
    res = run(objs, preds)
    m = {r["detection_id"]: r for r in res.matches.filter(
        pc.equal(res.matches["threshold_m"], 2.0)).to_pylist()}
    assert m[10]["pred_subclass"] == "static" and m[10]["gt_subclass"] is None
    assert m[11]["pred_subclass"] == "linear"
    assert m[0]["gt_subclass"] == "static" and m[1]["gt_subclass"] == "linear"
    # static: FP (score .95) before the TP → PR (0,0) (1,½)
    assert res.value("AP_det", subclass="static", threshold_m=2.0) == pytest.approx(
        ap_formula([(0, 0), (1, 0.5)], 1), abs=1e-12)
    # linear: TP then a lower FP → PR (1,1) (1,½)
    assert res.value("AP_det", subclass="linear", threshold_m=2.0) == pytest.approx(
        (89 * 0.9 + 0.4) / 90 / 0.9, abs=1e-12)
    assert res.value("AP_det", subclass="nonlinear") == 0.0  # no GT
    mean = res.value("AP_det", subclass="mean")
    parts = [res.value("AP_det", subclass=s) for s in ("static", "linear", "nonlinear")]
    assert mean == pytest.approx(sum(parts) / 3, abs=1e-12)


def test_incomplete_future_ignored_in_paper_dropped_in_reference():
    objs = [Obj(0, "a", line(10, 0), annotations_after=7), Obj(0, "short", line(-10, 0, steps=4))]
    preds = [as_prediction(objs[0], 0, 0.9), Pred(0, 1, line(-10, 0), 0.8)]
    paper = run(objs, preds)
    assert paper.summary["ground_truth"]["car"] == {
        "positives": {"all": 1, "static": 1, "linear": 0, "nonlinear": 0}, "ignored": 1}
    assert paper.value("AP_det") == pytest.approx(1.0, abs=1e-12)
    ign = [r for r in paper.matches.to_pylist() if r["detection_id"] == 1]
    assert all(r["ignored"] and not r["tp_det"] and r["instance_token"] == "short" for r in ign)
    ref = run(objs, preds, profile="reference")
    assert ref.value("AP_det") < 1.0  # the detection of the short track is a false positive
    # reference needs an annotation at t+7: a 7-step track with nothing after counts as short
    objs7 = [Obj(0, "a", line(10, 0), annotations_after=6)]
    assert run(objs7, preds[:1], profile="reference").summary["ground_truth"]["car"][
        "positives"]["all"] == 0
    # horizon 0: every box counts
    det = run(objs, preds, horizon=0)
    assert det.summary["ground_truth"]["car"]["positives"]["all"] == 2
    assert det.value("AP_det") == pytest.approx(1.0, abs=1e-12)


def test_range_points_and_box_cap():
    objs = [Obj(0, "near", line(10, 0)), Obj(0, "far", line(60, 0)),
            Obj(0, "empty", line(0, 20), points=0)]
    preds = [as_prediction(o, i, 0.9 - 0.1 * i) for i, o in enumerate(objs)]
    res = run(objs, preds)
    assert res.summary["ground_truth"]["car"]["positives"]["all"] == 1
    assert res.summary["predictions"]["car"]["out_of_range"] == 1
    # the detection on the zero-point GT is an FP below the TP
    assert res.value("AP_det") == pytest.approx((89 * 0.9 + 0.4) / 90 / 0.9, abs=1e-12)
    many = [Pred(0, i, line(-30 + 0.01 * i, -30), 0.5 - i * 1e-4) for i in range(510)]
    res = run(objs[:1], many + [as_prediction(objs[0], 1000, 0.001)])
    assert res.summary["predictions"]["car"]["over_max_boxes_per_sample"] == 11
    assert res.value("AP_det") == 0.0  # the TP was the 511th by score


def test_max_range_caps_every_class_range():
    cfg = make_config(classes=("car", "pedestrian"), max_range_m=25.6)
    assert [c.range_m for c in cfg.classes] == [25.6, 25.6]
    assert [c.range_m for c in make_config(classes=("car", "pedestrian"),
                                           max_range_m=45).classes] == [45.0, 40.0]
    # GT at 10 m and 30 m, a TP on each and a lone FP at 28 m: at 25.6 m only the 10 m pair
    # remains (the 30 m GT and both far detections are dropped, not counted as misses or FPs)
    objs = [Obj(0, "near", line(10, 0)), Obj(0, "mid", line(30, 0))]
    preds = [as_prediction(objs[0], 0, 0.9), as_prediction(objs[1], 1, 0.8),
             Pred(0, 2, line(0, 28), 0.95)]
    full = run(objs, preds)
    assert full.summary["ground_truth"]["car"]["positives"]["all"] == 2
    # FP first, then two TPs: precision 1/2 at recall 1/2, 2/3 at recall 1
    assert full.value("AP_det") == pytest.approx(ap_formula([(0, 0), (0.5, 0.5), (1.0, 2 / 3)], 2),
                                                 abs=1e-12)
    capped = run(objs, preds, max_range_m=25.6)
    assert capped.summary["ground_truth"]["car"]["positives"]["all"] == 1
    assert capped.summary["predictions"]["car"]["out_of_range"] == 2
    assert capped.value("AP_det") == pytest.approx(1.0, abs=1e-12)


def test_several_methods_in_one_table():
    objs = CARS[:2]
    good = [as_prediction(o, i, 0.9, method="good") for i, o in enumerate(objs)]
    bad = [Pred(0, i, line(-25, -25 + i * 5), 0.9, method="bad") for i in range(2)]
    res = run(objs, good + bad)
    assert res.value("AP_det", method="good") == pytest.approx(1.0, abs=1e-12)
    assert res.value("AP_det", method="bad") == 0.0


# ----------------------------------------------------------------------------- validation


def _valid():
    objs = CARS[:2]
    gt = world(objs, 2)
    preds = [as_prediction(o, i, 0.9) for i, o in enumerate(objs)] + [
        Pred(1, 0, line(0, 0), 0.5)]
    return gt, predictions_table(preds)


@pytest.mark.parametrize("mutate, message", [
    (lambda t: t.drop_columns(["yaw_rad"]), "missing column"),
    (lambda t: t.set_column(t.schema.get_field_index("x_m"), "x_m",
                            pa.array(["a"] * t.num_rows)), "has type"),
    (lambda t: t.set_column(t.schema.get_field_index("y_m"), "y_m",
                            pa.array([np.nan] + [0.0] * (t.num_rows - 1))), "NaN/inf"),
    (lambda t: t.set_column(t.schema.get_field_index("detection_score"), "detection_score",
                            pa.array([np.inf] * t.num_rows)), "NaN/inf"),
    (lambda t: pa.concat_tables([t, t.slice(0, 1)]), "duplicate"),
    (lambda t: t.slice(1), "without all steps"),
    (lambda t: t.set_column(1, "sample_token", pa.array(["nope"] * t.num_rows)),
     "unknown sample token"),
    (lambda t: t.set_column(5, "class", pa.array(["truck"] * t.num_rows)), "unknown class"),
])
def test_bad_predictions_raise_clear_errors(mutate, message):
    gt, table = _valid()
    with pytest.raises(FdInputError, match=message):
        evaluate(gt, mutate(table), make_config(), split="val")


def test_partial_coverage_is_an_error_unless_allowed():
    gt, table = _valid()
    part = table.filter(pc.equal(table["sample_token"], "s0000"))
    with pytest.raises(FdInputError, match="cover 1 of the 2 samples"):
        evaluate(gt, part, make_config(), split="val")
    res = evaluate(gt, part, make_config(), split="val", allow_subset=True)
    assert "restricted to the 1 covered samples of the 2" in res.summary["subset"]
    with pytest.raises(FdInputError, match="split"):
        evaluate(gt, table, make_config(), split="train")


def test_coverage_is_the_union_of_methods():
    """A method silent on a sample another method covers predicted nothing there (no error),
    and the ground truth of that sample still counts against it."""
    gt, table = _valid()
    other = table.filter(pc.equal(table["sample_token"], "s0001"))  # the FP only; GT is in s0000
    other = other.set_column(0, "method", pa.array(["silent"] * other.num_rows))
    both = pa.concat_tables([table, other])
    res = evaluate(gt, both, make_config(), split="val")
    assert res.summary["methods"]["silent"]["samples_with_predictions"] == 1
    full = evaluate(gt, table, make_config(), split="val")
    method = table["method"][0].as_py()
    assert res.value("AP_det", method=method) == full.value("AP_det", method=method)
    assert full.value("AP_det", method=method) > 0.99
    assert res.value("AP_det", method="silent") == 0.0  # s0000's cars are its misses


def test_detections_table_is_a_one_step_prediction():
    objs = CARS[:2]
    gt = world(objs)
    det = pa.Table.from_pylist([
        {"method": "d", "sample_token": "s0000", "detection_id": i, "class": "car",
         "x_m": float(o.xy[0][0]), "y_m": float(o.xy[0][1]), "z_m": 0.0, "w_m": 2.0,
         "l_m": 4.0, "h_m": 1.5, "yaw_rad": 0.0, "vx_mps": None, "vy_mps": None, "score": 0.8}
        for i, o in enumerate(objs)], schema=DETECTIONS)
    res = evaluate(gt, det, make_config(horizon_steps=0, classes=("car",)), split="val")
    assert res.value("AP_det") == pytest.approx(1.0, abs=1e-12)
    assert set(res.metrics["metric"].to_pylist()) == {"AP_det"}
    with pytest.raises(FdInputError, match="without all steps"):
        evaluate(gt, det, make_config(classes=("car",)), split="val")


def test_bad_options():
    with pytest.raises(FdInputError, match="profile"):
        make_config("best")
    with pytest.raises(FdInputError, match="class"):
        make_config(classes=("bus",))
    with pytest.raises(FdInputError, match="horizon"):
        make_config(horizon_steps=7)
    with pytest.raises(FdInputError, match="k"):
        make_config(ks=(0,))
    for bad in (0, -1.0, float("nan"), float("inf"), True, "25"):
        with pytest.raises(FdInputError, match="max-range-m"):
            make_config(max_range_m=bad)


# ----------------------------------------------------------------------------- workspace + CLI


def _workspace(tmp_path, objs, preds, n_samples):
    ws = tmp_path / "ws"
    tr, bx = gt_tables(objs)
    write_parquet_atomic(samples_table(n_samples), ws / "samples" / "x.parquet")
    write_parquet_atomic(tr, ws / "gt_tracks" / "x.parquet")
    write_parquet_atomic(bx, ws / "gt_boxes" / "x.parquet")
    write_parquet_atomic(predictions_table(preds), ws / "predictions" / "m.parquet")
    return ws


def test_cli_writes_results_and_fails_cleanly(tmp_path):
    from typer.testing import CliRunner

    from fd.cli import app, main

    objs = _mixed_world()
    preds = [as_prediction(o, i, 1.0 - 0.1 * i) for i, o in enumerate(objs)]
    ws = _workspace(tmp_path, objs, preds, 2)
    out = tmp_path / "eval"
    r = CliRunner().invoke(app, ["evaluate", "--data", str(ws), "--predictions",
                                 str(ws / "predictions"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "mAP_f" in r.output
    doc = json.loads((out / "evaluate.json").read_text())
    back = read_table(out / "matches.parquet")
    assert back.schema.equals(MATCHES) and back.num_rows > 0
    assert doc["config"]["profile"] == "paper"
    assert doc["config"]["classes"][1]["current_thresholds_m"] == [0.125, 0.25, 0.5, 1.0]
    res = evaluate_workspace(ws, ws / "predictions", classes=("car",), ks=(1,))
    assert res.value("AP_f", subclass="mean") == pytest.approx(1.0, abs=1e-12)
    # bad input: exit 2 via main(), nothing written
    out2 = tmp_path / "eval2"
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--data", str(ws), "--predictions", str(ws / "predictions"),
              "--split", "test", "--out", str(out2)])
    assert e.value.code == 2
    assert not (out2 / "metrics.parquet").exists()
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--data", str(ws), "--predictions", str(ws / "predictions"),
              "--max-range-m", "0", "--out", str(out2)])
    assert e.value.code == 2
    assert not out2.exists() or not any(out2.iterdir())
    r = CliRunner().invoke(app, ["evaluate", "--data", str(ws), "--predictions",
                                 str(ws / "predictions"), "--max-range-m", "30", "--out",
                                 str(out2)])
    assert r.exit_code == 0, r.output
    doc = json.loads((out2 / "evaluate.json").read_text())
    assert [c["range_m"] for c in doc["config"]["classes"]] == [30.0, 30.0]


# ----------------------------------------------------------------------------- properties


def _random_case(seed: int, n_samples=3):
    rng = np.random.default_rng(seed)
    objs, preds = [], []
    for s in range(n_samples):
        for j in range(int(rng.integers(1, 5))):
            v = rng.normal(0, 3, 2) * (rng.random() < 0.5)
            o = Obj(s, f"i{s}-{j}", line(*rng.uniform(-30, 30, 2), *v))
            objs.append(o)
            if rng.random() < 0.8:
                xy = np.asarray(o.xy) + rng.normal(0, 0.6, (7, 2)) * np.arange(7)[:, None] * 0.3
                preds.append(Pred(s, j, xy, float(rng.random())))
        for j in range(int(rng.integers(0, 3))):
            preds.append(Pred(s, 100 + j, line(*rng.uniform(-30, 30, 2), *rng.normal(0, 2, 2)),
                              float(rng.random())))
    return objs, preds


def _metric_dict(res):
    return {(r["method"], r["class"], r["subclass"], r["metric"], r["k"], r["threshold_m"],
             r["final_threshold_m"]): r["value"] for r in res.metrics.to_pylist()}


GRID = (0.2, 0.5, 0.8)  # scores drawn from three values: ties in every case


def _tied_case(seed: int, n_samples: int = 3):
    """Cars and pedestrians, 1–3 hypotheses per detection (one step-0 box, futures apart),
    detection and forecast scores drawn from GRID so that both tie."""
    rng = np.random.default_rng(seed)
    objs, preds = [], []

    def hypotheses(s, det, xy, cls, size):
        score = float(rng.choice(GRID))
        for h in range(int(rng.integers(1, 4))):
            drift = rng.normal(0, 0.8, (7, 2)) * np.arange(7)[:, None] * 0.3 * (h > 0)
            preds.append(Pred(s, det, xy + drift, score, cls=cls, hyp=h,
                              fscore=float(rng.choice(GRID)), size=size))

    for s in range(n_samples):
        for j in range(int(rng.integers(2, 6))):
            cls = "pedestrian" if rng.random() < 0.4 else "car"
            size = (0.7, 0.7) if cls == "pedestrian" else (2.0, 4.0)
            v = rng.normal(0, 1.5 if cls == "pedestrian" else 3, 2) * (rng.random() < 0.6)
            o = Obj(s, f"i{s}-{j}", line(*rng.uniform(-25, 25, 2), *v), cls=cls, size=size)
            objs.append(o)
            if rng.random() < 0.85:
                hypotheses(s, j, np.asarray(o.xy) + rng.normal(0, 0.3, 2), cls, size)
        for j in range(int(rng.integers(0, 3))):
            cls = "pedestrian" if rng.random() < 0.4 else "car"
            hypotheses(s, 100 + j, line(*rng.uniform(-25, 25, 2), *rng.normal(0, 2, 2)), cls,
                       (0.7, 0.7) if cls == "pedestrian" else (2.0, 4.0))
    return objs, preds


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), perm_seed=st.integers(0, 10_000), tied=st.booleans())
def test_row_permutation_does_not_change_metrics(seed, perm_seed, tied):
    """Any row order gives the same metrics: continuous scores (one hypothesis, cars) and the
    hard case, tied detection and forecast scores over several hypotheses, pedestrians too."""
    objs, preds = (_tied_case if tied else _random_case)(seed)
    table = predictions_table(preds)
    perm = np.random.default_rng(perm_seed).permutation(table.num_rows)
    classes = ("car", "pedestrian")
    a = _metric_dict(run(objs, table, ks=(1, 2, 5), classes=classes))
    b = _metric_dict(run(objs, table.take(pa.array(perm)), ks=(1, 2, 5), classes=classes))
    assert a.keys() == b.keys()
    for key in a:
        if a[key] is None:
            assert b[key] is None
        else:
            assert b[key] == pytest.approx(a[key], abs=1e-12), key


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), x=st.floats(-30, 30), y=st.floats(-30, 30))
def test_adding_a_lowest_scored_false_positive_never_raises_ap(seed, x, y):
    objs, preds = _random_case(seed)
    # a false positive at every threshold: ≥ 4 m from every GT of its sample
    assume(all(np.hypot(o.xy[0][0] - x, o.xy[0][1] - y) >= 4.0 for o in objs if o.sample == 0))
    low = min([p.score for p in preds] + [1.0]) / 2
    before = _metric_dict(run(objs, preds))
    after = _metric_dict(run(objs, preds + [Pred(0, 999, line(x, y), low)]))
    for key, v in before.items():
        if key[3] in ("AP_det", "AP_f"):
            assert after[key] <= v + 1e-12, key


def _grazes(a: np.ndarray, b: np.ndarray, eps: float = 1e-6) -> bool:
    """Whether boxes a, b (1, 5) are within eps of touching: shapely's verdict on overlap
    changes when both are grown or shrunk by eps (float rounding decides such cases)."""
    d = np.array([0.0, 0.0, eps, eps, 0.0])
    grown = bev_iou(tuple((a + d).T), tuple((b + d).T))[0] > 0
    shrunk = bev_iou(tuple((a - d).T), tuple((b - d).T))[0] > 0
    return grown != shrunk


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=6, max_size=6),
       st.lists(st.floats(0.2, 4), min_size=4, max_size=4))
def test_boxes_overlap_equals_shapely_iou_positive(c, size):
    a = np.array([[c[0], c[1], size[0], size[1], c[2]]])
    b = np.array([[c[3], c[4], size[2], size[3], c[5]]])
    assume(not _grazes(a, b))
    iou = bev_iou(tuple(a.T), tuple(b.T))[0]
    assert bool(boxes_overlap(a, b)[0]) == bool(iou > 0), iou


def test_boxes_overlap_hand_cases():
    """A 2 × 4 car along +x at the origin spans x ∈ [−2, 2], y ∈ [−1, 1]."""
    car = np.array([0.0, 0.0, 2.0, 4.0, 0.0])
    cases = [
        ((4.0, 0.0, 2.0, 4.0, 0.0), False),  # end to end at x = 2: touching is no overlap
        ((3.9, 0.0, 2.0, 4.0, 0.0), True),  # 0.1 m nose to tail
        ((0.0, 2.0, 2.0, 4.0, 0.0), False),  # side by side at y = 1
        # a 1 m square turned 45°: its corner reaches x = centre − √½
        ((2.6, 0.0, 1.0, 1.0, np.pi / 4), True),  # 1.893 < 2
        ((2.8, 0.0, 1.0, 1.0, np.pi / 4), False),  # 2.093 > 2
    ]
    b = np.array([box for box, _ in cases])
    a = np.tile(car, (len(cases), 1))
    assert boxes_overlap(a, b).tolist() == [want for _, want in cases]
    iou = bev_iou(tuple(a.T), tuple(b.T))
    assert iou[1] == pytest.approx(0.2 / (8 + 8 - 0.2), abs=1e-12)
    assert iou[0] == iou[2] == iou[4] == 0.0


def test_prediction_subclass_uses_the_real_keyframe_offset():
    """Keyframes at 0, 0.5 and 1.02 s: 2 steps from the first are 1.02 s, from the others the
    scene ends first and the nominal 0.5 s per step (1.0 s) stands in."""
    samples = pa.table({"sample_token": ["a", "b", "c"], "split": ["val"] * 3,
                        "timestamp_us": pa.array([0, 500_000, 1_020_000], pa.int64()),
                        "next_token": ["b", "c", ""], "ego_x_m": [0.0] * 3,
                        "ego_y_m": [0.0] * 3})
    s = Samples.from_table(samples)
    assert s.horizon_dt_s(np.array([0, 1, 2]), 2).tolist() == [1.02, 1.0, 1.0]
    assert s.horizon_dt_s(np.array([0, 2]), 1).tolist() == [0.5, 0.5]


# ----------------------------------------------------------------------------- speed paths
# The fast paths (candidate pre-filter in greedy_match, views instead of copies, streamed
# matches file) must give exactly what the plain computation gives.


def _naive_greedy(group, rank, xy, gt_pad, gt_xy, thresholds, gate=None):
    """The greedy matching written as plain loops (reference for `greedy_match`)."""
    out = np.full((len(thresholds), group.size), -1, np.int64)
    for t, thr in enumerate(thresholds):
        taken = set()
        for d in sorted(range(group.size), key=lambda i: (group[i], rank[i])):
            best, best_d = None, np.inf
            for slot, g in enumerate(gt_pad[group[d]]):
                if g < 0 or (group[d], slot) in taken or (gate is not None and not gate[d, slot]):
                    continue
                dist = math.hypot(*(gt_xy[g] - xy[d]))
                if dist < best_d:
                    best, best_d = slot, dist
            if best is not None and best_d < thr:
                out[t, d] = gt_pad[group[d], best]
                taken.add((group[d], best))
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), use_gate=st.booleans())
def test_greedy_match_equals_plain_loops(seed, use_gate):
    rng = np.random.default_rng(seed)
    n_groups = int(rng.integers(1, 6))
    gt_group = rng.integers(0, n_groups, int(rng.integers(0, 15)))
    gt_xy = rng.uniform(-6, 6, (gt_group.size, 2))  # continuous: no exact distance ties, whose
    # order floating-point rounding decides differently in the two implementations
    gt_pad, _ = padded(gt_group, n_groups)
    n_d = int(rng.integers(1, 30))
    group = rng.integers(0, n_groups, n_d)
    # many detections far from every GT (skipped by the pre-filter), some close to one
    near = (rng.random(n_d) < 0.5) & (gt_group.size > 0)
    xy = rng.uniform(-30, 30, (n_d, 2))
    if gt_group.size:
        g = rng.integers(0, gt_group.size, n_d)
        group = np.where(near, gt_group[g], group)
        xy = np.where(near[:, None], gt_xy[g] + rng.normal(0, 1.0, (n_d, 2)), xy)
    rank = np.zeros(n_d, np.int64)
    for gr in range(n_groups):
        i = np.flatnonzero(group == gr)
        rank[i] = rng.permutation(i.size)
    gate = rng.random((n_d, gt_pad.shape[1])) < 0.7 if use_gate else None
    thr = (0.5, 1.0, 2.0, 4.0)
    got = greedy_match(group, rank, xy, gt_pad, gt_xy, thr, gate)
    assert np.array_equal(got, _naive_greedy(group, rank, xy, gt_pad, gt_xy, thr, gate))


def test_hypotheses_are_views_of_ordered_input_and_equal_for_shuffled_input():
    objs, preds = _random_case(3, n_samples=4)
    gt = world(objs, 4)
    table = predictions_table(preds)  # in (sample, detection, hypothesis, step) order
    a = load_hypotheses(table, gt.samples, 6, ("car",))
    assert table.column("x_m").num_chunks == 1
    assert np.shares_memory(a.x, table.column("x_m").chunk(0).to_numpy())  # no copy
    perm = np.random.default_rng(0).permutation(table.num_rows)
    b = load_hypotheses(table.take(pa.array(perm)), gt.samples, 6, ("car",))
    for name in ("x", "y", "w", "l", "yaw", "velocity0", "hyp_forecast_score", "score",
                 "detection_id", "sample_idx", "first", "count"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.boxes.shape == (a.x.shape[0], 7, 5)
    assert np.array_equal(a.boxes[..., 0], a.x) and np.array_equal(a.box(6)[:, 4], a.yaw[:, 6])


def test_matches_file_equals_the_in_memory_table_and_timings_are_reported(tmp_path):
    objs, preds = _random_case(7, n_samples=3)
    ws = _workspace(tmp_path, objs, preds, 3)
    out = tmp_path / "eval"
    res = evaluate_workspace(ws, ws / "predictions", classes=("car",), ks=KS, out=out)
    back = read_table(out / "matches.parquet")  # streamed one part per row group
    assert back.schema.equals(MATCHES)
    assert res.num_matches == back.num_rows == res.matches.num_rows > 0
    assert back.equals(res.matches)
    doc = json.loads((out / "evaluate.json").read_text())
    assert list(doc["summary"]["timings_s"]) == ["load", "match", "metrics", "write"]
    assert all(v >= 0 for v in doc["summary"]["timings_s"].values())


def test_matches_file_is_byte_reproducible_and_dictionary_encoded(tmp_path):
    """Two evaluations write the same bytes. The instance_token dictionary holds unique tokens:
    one entry per ground-truth row (tokens repeat across keyframes) made the Parquet writer fall
    back to plain encoding and leave an unread page of arbitrary bytes in the file."""
    objs, preds = _random_case(7, n_samples=3)
    # object j of every sample is one instance seen again (as in a real scene)
    objs = [dataclasses.replace(o, instance="i" + o.instance.split("-")[1]) for o in objs]
    ws = _workspace(tmp_path, objs, preds, 3)
    files = []
    for name in ("a", "b"):
        evaluate_workspace(ws, ws / "predictions", classes=("car",), ks=KS, out=tmp_path / name)
        files.append(tmp_path / name / "matches.parquet")
    assert files[0].read_bytes() == files[1].read_bytes()
    meta = pq.ParquetFile(files[0]).metadata
    col = [meta.row_group(0).column(c).path_in_schema for c in range(meta.num_columns)]
    chunk = meta.row_group(0).column(col.index("instance_token"))
    assert "RLE_DICTIONARY" in chunk.encodings
    gt_tokens = pq.read_table(ws / "gt_tracks").column("instance_token").to_pylist()
    assert len(set(gt_tokens)) < len(gt_tokens)  # the case has repeated tokens


def test_failed_matches_write_leaves_nothing_behind(tmp_path):
    """write_matches writes through pipeline.io.atomic_path: an error while streaming leaves
    neither the target nor a temp file, and an earlier file of that name untouched."""
    objs, preds = _random_case(7, n_samples=3)
    res = run(objs, preds, ks=(1, 5))
    path = tmp_path / "m" / "matches.parquet"
    write_matches(res.match_parts.tables(), path)
    before = path.read_bytes()

    def broken():
        yield from list(res.match_parts.tables())[:2]
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_matches(broken(), path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["matches.parquet"]
    assert path.read_bytes() == before


def test_read_table_options(tmp_path):
    """One reader for every table: a folder of files in name order, dot-files skipped,
    `columns` and `read_dictionary` options, clear errors."""
    _, preds = _random_case(7, n_samples=2)
    table = predictions_table(preds)
    write_parquet_atomic(table.slice(0, 7), tmp_path / "p" / "b.parquet")
    write_parquet_atomic(table.slice(7), tmp_path / "p" / "a.parquet")
    write_parquet_atomic(table, tmp_path / "p" / ".hidden.parquet")
    back = read_table(tmp_path / "p", "predictions", columns=["sample_token", "x_m"],
                      read_dictionary=["sample_token", "method"])
    assert back.column_names == ["sample_token", "x_m"]
    assert pa.types.is_dictionary(back.schema.field("sample_token").type)
    want = pa.concat_tables([table.slice(7), table.slice(0, 7)])
    assert back.column("x_m").to_pylist() == want.column("x_m").to_pylist()
    assert back.column("sample_token").to_pylist() == want.column("sample_token").to_pylist()
    assert read_table(tmp_path / "p" / "b.parquet").equals(table.slice(0, 7))
    with pytest.raises(FdInputError, match="predictions not found"):
        read_table(tmp_path / "nope", "predictions")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FdInputError, match="holds no .parquet files"):
        read_table(tmp_path / "empty", "predictions")
