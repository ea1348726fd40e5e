"""Results that must never be silently wrong: the table contract's value rules
(`schemas.validate`), method names (`schemas.check_method_name`) and recorded coverage
(`schemas.COVERED_KEY`), through every writer and reader that uses them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_baselines import SCENES, make_dets, make_samples

from baselines.constant import Baseline, run_baselines, write_baselines
from pipeline.errors import FdInputError
from pipeline.formats import read_futuredet_json, read_nuscenes_json, yaw_to_quaternion
from pipeline.schemas import (
    COVERED_KEY,
    DETECTIONS,
    PREDICTIONS,
    check_method_name,
    detections_to_predictions,
    listed_sample_index,
    listed_sample_tokens,
    validate,
    with_covered_samples,
)


def _box(token, x=1.0, name="car", **kw):
    box = {"sample_token": token, "translation": [x, 2.0, 1.0], "size": [1.9, 4.5, 1.6],
           "rotation": yaw_to_quaternion(np.array([0.3]))[0].tolist(), "velocity": [1.0, 0.0],
           "detection_name": name, "detection_score": 0.5, "attribute_name": ""}
    box.update(kw)
    return box


def _cli(argv: list[str], capsys) -> tuple[int, str]:
    """Run `fd ARGV` through the console entry point → (exit code, stderr)."""
    from fd.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    return exit_.value.code, capsys.readouterr().err


def _write(tmp_path, results, name="r.json") -> object:
    path = tmp_path / name
    path.write_text(json.dumps({"meta": {}, "results": results}))
    return path


# --- method names ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["simdet", "simdet+cv", "my.model-v2_1", "A" * 100, "9"])
def test_method_name_accepted(name):
    assert check_method_name(name) == name


@pytest.mark.parametrize("name", ["", "../../x", "a/b", ".hidden", "..", "a b", "a\\b",
                                  "A" * 101, "caf\u00e9", "x\n", "a:b", "*"])
def test_method_name_refused(name):
    with pytest.raises(FdInputError, match="method name"):
        check_method_name(name)


def test_every_writer_refuses_a_bad_method_name(tmp_path, capsys):
    from pipeline.simdet import SimDetConfig

    with pytest.raises(FdInputError, match="bad method name"):
        SimDetConfig(method="../../x")
    path = _write(tmp_path, {"s": [_box("s")]})
    for reader in (read_nuscenes_json, read_futuredet_json):
        with pytest.raises(FdInputError, match="bad method name"):
            reader(path, "../x")
    # the baseline's derived name is checked as well
    dets = make_dets([{"sample_token": "A-0", "method": "a b"}])
    with pytest.raises(FdInputError, match="method"):
        run_baselines(dets, make_samples({"A": SCENES["A"]}), [Baseline.CV])
    # the CLI: one line, exit 2, nothing written
    out = tmp_path / "out"
    for argv in (["detect", "--simulated", "--data", str(tmp_path), "--method", "../../x",
                  "--out", str(out / "d.parquet")],
                 ["import", "--data", str(tmp_path), "--format", "nuscenes-json",
                  "--method", "a b", str(path), "--out", str(out / "i.parquet")]):
        code, err = _cli(argv, capsys)
        assert code == 2, err
        assert err.startswith("fd: error: ") and "method" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_infer_refuses_a_bad_method_name(tmp_path):
    from futuredet.infer import infer

    with pytest.raises(FdInputError, match="bad method name"):
        infer(tmp_path, tmp_path, method="../x", progress=False)
    run = tmp_path / "run one"
    run.mkdir()
    with pytest.raises(FdInputError, match="pass --method"):
        infer(run, tmp_path, progress=False)


# --- the table contract ---------------------------------------------------------------------

def _dets(**col) -> pa.Table:
    rows = [{"sample_token": f"s{i}", "detection_id": i} for i in range(4)]
    t = make_dets(rows)
    for name, values in col.items():
        t = t.set_column(t.schema.get_field_index(name), name,
                         pa.array(values, DETECTIONS.field(name).type))
    return t


@pytest.mark.parametrize("column, values, what", [
    ("x_m", [0.0, np.nan, 1.0, np.nan], "2 NaN/inf value"),
    ("y_m", [0.0, 1.0, np.inf, 0.0], "1 NaN/inf value"),
    ("yaw_rad", [0.0, 1.0, 0.0, -np.inf], "1 NaN/inf value"),
    ("score", [0.1, None, 0.3, 0.4], "1 NULL value"),
    ("score", [0.1, 0.2, np.nan, 0.4], "1 NaN/inf value"),
    ("w_m", [1.0, 1.0, 0.0, 1.0], "1 ≤ 0 value"),
    ("h_m", [-1.0, 1.0, 1.0, -2.0], "2 ≤ 0 value"),
    ("vx_mps", [0.0, np.inf, 0.0, 0.0], "1 NaN/inf value"),
    ("detection_id", [0, -1, 2, 3], "1 negative value"),
    ("sample_token", ["s0", None, "s2", "s3"], "1 NULL value"),
])
def test_validate_names_column_count_and_row(column, values, what):
    t = _dets(**{column: values})
    bad = next(i for i, v in enumerate(values)
               if v is None or (isinstance(v, float) and not np.isfinite(v))
               or (column in ("w_m", "h_m") and v <= 0) or (column == "detection_id" and v < 0))
    with pytest.raises(FdInputError, match=f"column {column} has {what}") as err:
        validate(t, DETECTIONS, "detections")
    if column != "sample_token":
        assert f"sample_token s{bad}" in str(err.value)


def test_validate_accepts_valid_tables_and_keeps_metadata():
    t = with_covered_samples(_dets(vx_mps=[None, 1.0, None, 2.0], score=[-3.0, 0.0, 7.5, 1.0]),
                             ["s0", "s9"])
    out = validate(t, DETECTIONS, "detections")  # NULL velocity, any finite score
    assert out.equals(t.select(DETECTIONS.names))
    assert listed_sample_tokens(out) == ["s0", "s9"]
    p = detections_to_predictions(out)
    validate(p, PREDICTIONS, "predictions")
    with pytest.raises(FdInputError, match="column step has 1 > 6 value"):
        validate(p.set_column(p.schema.get_field_index("step"), "step",
                              pa.array([0, 7, 0, 0], pa.int8())), PREDICTIONS, "predictions")


# --- submission JSON ------------------------------------------------------------------------

@pytest.mark.parametrize("change, message", [
    ({"translation": [float("nan"), 2.0, 1.0]}, "column x_m has 1 NaN/inf value"),
    ({"translation": [1.0, float("inf"), 1.0]}, "column y_m has 1 NaN/inf value"),
    ({"size": [0.0, 4.5, 1.6]}, "column w_m has 1 ≤ 0 value"),
    ({"rotation": [0.0, 0.0, 0.0, 0.0]}, "1 box(es) with a rotation quaternion of zero"),
    ({"rotation": [float("nan"), 0.0, 0.0, 1.0]}, "rotation quaternion of zero or non-finite"),
    ({"detection_score": None}, "bad score"),
    ({"detection_score": float("nan")}, "column score has 1 NaN/inf value"),
    ({"velocity": [float("inf"), 0.0]}, "column vx_mps has 1 NaN/inf value"),
])
def test_nuscenes_json_invalid_boxes_are_refused(tmp_path, change, message):
    path = _write(tmp_path, {"s0": [_box("s0")], "s1": [_box("s1"), _box("s1", **change)]})
    with pytest.raises(FdInputError, match=message.replace("(", r"\(").replace(")", r"\)")) \
            as err:
        read_nuscenes_json(path, "m")
    assert "s1" in str(err.value)


def test_nuscenes_json_missing_score_is_refused_with_a_count(tmp_path):
    boxes = [_box("s0"), _box("s0"), _box("s0")]
    del boxes[1]["detection_score"], boxes[2]["detection_score"]
    with pytest.raises(FdInputError, match=r"2 box\(es\) with no detection_score, e.g. .*"
                                           r"results\[s0\]\[1\]"):
        read_nuscenes_json(_write(tmp_path, {"s0": boxes}), "m")


def test_nan_velocity_means_unknown(tmp_path):
    path = _write(tmp_path, {"s0": [_box("s0", velocity=[float("nan"), float("nan")])]})
    table, _ = read_nuscenes_json(path, "m")
    assert table.column("vx_mps").null_count == 1


def test_futuredet_json_invalid_forecast_box_is_refused(tmp_path):
    good = _box("s0", forecast_boxes=[_box("s0", x=float(k)) for k in range(7)],
                forecast_score=0.4)
    bad = json.loads(json.dumps(good))
    bad["forecast_boxes"][3]["translation"][0] = float("nan")
    with pytest.raises(FdInputError, match="column x_m has 1 NaN/inf value"):
        read_futuredet_json(_write(tmp_path, {"s0": [good, bad]}), "m")
    bad = dict(good, forecast_boxes="no")
    with pytest.raises(FdInputError, match="forecast_boxes is not a list"):
        read_futuredet_json(_write(tmp_path, {"s0": [bad]}), "m")


def test_malformed_json_gives_one_error(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text('{"results": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(FdInputError, match="nested too deeply"):
        read_nuscenes_json(path, "m")
    with pytest.raises(FdInputError, match="must be an object"):
        read_nuscenes_json(_write(tmp_path, {"s0": [3]}), "m")


def test_cli_import_of_nan_writes_nothing(tmp_path, capsys):
    path = _write(tmp_path, {"s0": [_box("s0", translation=[float("nan"), 0.0, 0.0])]})
    out = tmp_path / "W" / "x.parquet"
    code, err = _cli(["import", "--data", str(tmp_path / "W"), "--format", "nuscenes-json",
                      "--method", "m", str(path), "--out", str(out)], capsys)
    assert code == 2 and err.startswith("fd: error: ") and "column x_m has 1 NaN/inf" in err
    assert "Traceback" not in err
    assert not (tmp_path / "W").exists()


# --- coverage -------------------------------------------------------------------------------

def test_import_records_every_listed_sample(tmp_path):
    path = _write(tmp_path, {"s0": [_box("s0")], "s1": [_box("s1", name="bus")], "s2": []})
    for reader in (read_nuscenes_json, read_futuredet_json):
        table, _ = reader(path, "m")
        assert set(table.column("sample_token").to_pylist()) == {"s0"}
        assert listed_sample_tokens(table) == ["s0", "s1", "s2"]
        # the record survives the Parquet round trip
        pq.write_table(table, tmp_path / "t.parquet")
        back = pq.read_table(tmp_path / "t.parquet")
        assert listed_sample_tokens(back) == ["s0", "s1", "s2"]
        assert listed_sample_index(back, np.array(["s2", "x", "s0", "s1"])).tolist() == [2, 3, 0]
        with pytest.raises(FdInputError, match="1 covered sample token"):
            listed_sample_index(back, np.array(["s0", "s1"]))


def test_malformed_coverage_record_is_refused():
    t = DETECTIONS.empty_table().replace_schema_metadata({COVERED_KEY: b'{"a": 1}'})
    with pytest.raises(FdInputError, match="not a JSON list"):
        listed_sample_tokens(t)
    assert listed_sample_tokens(DETECTIONS.empty_table()) == []
    assert listed_sample_tokens(object()) == []


def test_run_baselines_carries_coverage(tmp_path):
    ws = tmp_path / "W"
    (ws / "samples").mkdir(parents=True)
    pq.write_table(make_samples({"A": SCENES["A"]}, split="val"), ws / "samples" / "A.parquet")
    pq.write_table(make_samples({"B": SCENES["B"]}, split="train"), ws / "samples" / "B.parquet")
    (ws / "detections").mkdir()
    # A-1 is covered without a detection; A-0's only detection moves (cp-static drops it)
    dets = with_covered_samples(make_dets([{"sample_token": "A-0", "vx_mps": 5.0},
                                           {"sample_token": "B-0"}]), ["A-0", "A-1", "B-0"])
    pq.write_table(dets, ws / "detections" / "det.parquet")
    out, preds = write_baselines(ws, "det", [Baseline.CP_STATIC], split="val")
    assert preds.num_rows == 0
    assert listed_sample_tokens(pq.read_table(out)) == ["A-0", "A-1"]
    out, _ = write_baselines(ws, "det", [Baseline.CV], out=tmp_path / "all.parquet")
    assert listed_sample_tokens(pq.read_table(out)) == ["A-0", "A-1", "B-0"]


def test_run_baselines_refuses_invalid_detections(tmp_path):
    ws = tmp_path / "W"
    (ws / "samples").mkdir(parents=True)
    pq.write_table(make_samples({"A": SCENES["A"]}), ws / "samples" / "A.parquet")
    (ws / "detections").mkdir()
    pq.write_table(make_dets([{"sample_token": "A-0"}, {"sample_token": "A-1", "detection_id": 4,
                                                        "x_m": float("nan")}]),
                   ws / "detections" / "det.parquet")
    with pytest.raises(FdInputError, match="column x_m has 1 NaN/inf value.*A-1, detection_id 4"):
        write_baselines(ws, "det", [Baseline.CV])
    assert not (ws / "predictions").exists()


# --- pictures that agree with the numbers ---------------------------------------------------

def test_pr_plot_draws_the_precision_ap_integrates(real_workspace, tmp_path, monkeypatch):
    """On a real evaluation, the plotted precision at the 101 recall points is the precision
    the evaluator's AP_f averages: for every method, threshold pair and subclass panel,
    mean(max(p − 0.1, 0)) over recall > 0.1, / 0.9, equals the AP_f of metrics.parquet —
    both for `pr_curve` and for the line `plot_pr` draws (read back from the figure)."""
    import shutil

    import reports.plots as plots_mod
    from pipeline.evaluate import evaluate_workspace
    from pipeline.simdet import write_simdet
    from reports.plots import _PR_SQL, RECALLS, SUBCLASS_PANELS, plot_pr, pr_curve
    from reports.query import connect, execute
    from reports.render import DAGGER

    w = tmp_path / "real"
    shutil.copytree(real_workspace, w)
    write_simdet(w)
    preds, _ = write_baselines(w, "simdet", [Baseline.CP_STATIC, Baseline.CV])
    res = evaluate_workspace(w, preds, split="mini_val", ks=(1,), out=w / "eval")
    npos = json.loads((w / "eval" / "evaluate.json").read_text())["summary"]["ground_truth"]
    metrics = res.metrics.to_pylist()
    checked, rising = 0, False
    for cls in ("car", "pedestrian"):
        con = connect({"matches": [w / "eval" / "matches.parquet"]})
        rows = execute(con, _PR_SQL, {"class": cls, "k": 1})
        con.close()
        data = {c: rows.column(c).to_numpy(zero_copy_only=False) for c in
                ("method", "threshold_m", "label", "detection_score", "tp_f")}
        for r in metrics:
            if (r["class"], r["metric"], r["k"]) != (cls, "AP_f", 1) or r["threshold_m"] is None \
                    or r["subclass"] not in SUBCLASS_PANELS:
                continue
            p = pr_curve(data, r["method"], r["threshold_m"], r["subclass"],
                         npos[cls]["positives"].get(r["subclass"], 0))
            ap = float(np.mean(np.maximum(p[RECALLS > 0.1 + 1e-9] - 0.1, 0))) / 0.9
            assert ap == pytest.approx(r["value"], abs=1e-12), r
            rising |= bool(np.any(np.diff(p) > 1e-9))  # no max-precision envelope
            checked += 1
    assert checked >= 2 * 2 * 4 * 4 and rising
    assert plot_pr(workspace=w, cls="pedestrian").stat().st_size > 20_000

    drawn: list[dict] = []  # per figure: panel → method → (x, y) of its line

    def capture(fig, out):
        drawn.append({ax.get_title().split(" (")[0]: {
            ln.get_label().removesuffix(DAGGER): (ln.get_xdata(), ln.get_ydata())
            for ln in ax.get_lines() if not ln.get_label().startswith("_")}
            for ax in fig.axes})
        plots_mod._plt().close(fig)
        return Path(out)

    monkeypatch.setattr(plots_mod, "_save", capture)
    drawn_checked = 0
    for cls in ("car", "pedestrian"):
        per_threshold = []
        for t in sorted({r["threshold_m"] for r in metrics
                         if r["class"] == cls and r["threshold_m"] is not None}):
            plot_pr(workspace=w, cls=cls, threshold_m=t)
            panels = drawn[-1]
            assert sorted(panels) == sorted(SUBCLASS_PANELS)
            per_threshold.append(panels)
            for r in metrics:
                if (r["class"], r["metric"], r["k"], r["threshold_m"]) != (cls, "AP_f", 1, t) \
                        or r["subclass"] not in SUBCLASS_PANELS:
                    continue
                x, y = panels[r["subclass"]][r["method"]]
                assert np.array_equal(x, RECALLS)
                ap = float(np.mean(np.maximum(y[RECALLS > 0.1 + 1e-9] - 0.1, 0))) / 0.9
                assert ap == pytest.approx(r["value"], abs=1e-12), (r, "as drawn")
                drawn_checked += 1
        plot_pr(workspace=w, cls=cls)  # the default figure: the mean over thresholds
        for sub, lines in drawn[-1].items():
            for method, (_, y) in lines.items():
                want = np.mean([p[sub][method][1] for p in per_threshold], axis=0)
                np.testing.assert_allclose(y, want, rtol=0, atol=1e-12)
    assert drawn_checked >= 2 * 2 * 4 * 4
