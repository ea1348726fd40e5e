"""Reports (SQL → markdown/csv/latex), `fd query` (read-only views), plots."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import tiny

from baselines.constant import Baseline, write_baselines
from pipeline.errors import FdInputError
from pipeline.schemas import MATCHES, METRICS, PREDICTIONS
from pipeline.simdet import write_simdet
from reports.plots import interpolated_precision, plot_bev, plot_pr
from reports.query import OutputFormat, query_workspace, workspace_tables
from reports.render import (
    ReportFormat,
    ReportTable,
    best_rows,
    load_report,
    parse_report,
    report_table,
)


def metric_rows() -> list[dict]:
    """Two methods, car K=1 (Table 1 numbers of the paper for CP and FaF*) + noise rows that
    the report must ignore (per-threshold values, another K, another class)."""
    rows = []

    def add(method, metric, sub, v, k=1, cls="car", th=None):
        rows.append({"method": method, "class": cls, "subclass": sub, "metric": metric, "k": k,
                     "threshold_m": th, "final_threshold_m": None if th is None else 2 * th,
                     "value": v})

    table1 = {"cp": (0.38, 0.63, 0.48, 0.76, 0.37, 0.64, 0.663, 0.0, 0.0, 0.221),
              "faf": (0.74, 1.59, 0.83, 1.69, 0.73, 1.56, 0.648, 0.222, 0.075, 0.315)}
    for m, v in table1.items():
        for name, x in zip(("ADE@60", "FDE@60", "ADE@90", "FDE@90", "ADE", "FDE"), v[:6]):
            add(m, name, "all", x)
            add(m, name, "all", 99.0, th=1.0)  # per-threshold: not in the table
            add(m, name, "all", 99.0, k=5)
            add(m, name, "static", 0.01)  # per-subclass displacement: not in the table
        for sub, x in zip(("static", "linear", "nonlinear", "mean"), v[6:]):
            add(m, "AP_f", sub, x)
            add(m, "AP_f", sub, 0.999, th=4.0)
            add(m, "AP_f", sub, x + 0.05, k=5)
            add(m, "AP_det", sub, x + 0.1)
        add(m, "AP_f", "mean", 0.9, cls="pedestrian")
    add("cv", "AP_f", "mean", 0.40)  # a third method with only mAP_f
    return rows


@pytest.fixture()
def ws(tmp_path) -> Path:
    w = tmp_path / "W"
    (w / "eval").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(metric_rows(), schema=METRICS), w / "eval" / "metrics.parquet")
    return w


# golden; changed (issue 36): missing values print "–" (was "-") with a footnote saying why
BREAKDOWN_MD = """\
| Method | ADE@60 ↓ | FDE@60 ↓ | ADE@90 ↓ | FDE@90 ↓ | ADE avg ↓ | FDE avg ↓ | AP_f static ↑ | AP_f linear ↑ | AP_f non-linear ↑ | mAP_f ↑ |
|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|
| cp | **0.38** | **0.63** | **0.48** | **0.76** | **0.37** | **0.64** | **66.3** | 0.0 | 0.0 | 22.1 |
| cv | – | – | – | – | – | – | – | – | – | **40.0** |
| faf | 0.74 | 1.59 | 0.83 | 1.69 | 0.73 | 1.56 | 64.8 | **22.2** | **7.5** | 31.5 |

–: not measured: a recall the method never reaches (ADE/FDE@r), or a subclass without ground truth or predictions (its mean is then NULL too).

Metric breakdown (paper Table 1); class car, K=1
"""


def test_breakdown_markdown_exact(ws):
    assert report_table(ReportTable.BREAKDOWN, workspace=ws) == BREAKDOWN_MD


def test_breakdown_csv_and_latex(ws):
    csv = report_table(ReportTable.BREAKDOWN, workspace=ws, fmt=ReportFormat.CSV)
    assert csv.splitlines() == [
        ("Method,ADE@60,FDE@60,ADE@90,FDE@90,ADE avg,FDE avg,AP_f static,AP_f linear,"
        "AP_f non-linear,mAP_f"),
        "cp,0.38,0.63,0.48,0.76,0.37,0.64,66.3,0.0,0.0,22.1",
        "cv,,,,,,,,,,40.0",
        "faf,0.74,1.59,0.83,1.69,0.73,1.56,64.8,22.2,7.5,31.5",
    ]
    tex = report_table(ReportTable.BREAKDOWN, workspace=ws, fmt=ReportFormat.LATEX)
    assert r"\begin{tabular}{lcccccccccc}" in tex
    assert r"cp & \textbf{0.38} & \textbf{0.63}" in tex
    assert r"AP\_f static ($\uparrow$)" in tex
    assert r"faf & 0.74 & 1.59 & 0.83 & 1.69 & 0.73 & 1.56 & 64.8 & \textbf{22.2} & " \
           r"\textbf{7.5} & 31.5 \\" in tex


def test_breakdown_k5_and_eval_dir(ws):
    md = report_table(ReportTable.BREAKDOWN, eval_dir=ws / "eval", k=5)
    cp = next(line for line in md.splitlines() if line.startswith("| cp "))
    # K=5 rows: ADE 99.0 for both methods (a tie: both marked), AP_f = K=1 value + 5 points
    assert cp == ("| cp" + " | **99.00**" * 6 + " | **71.3** | 5.0 | 5.0 | 27.1 |")
    md2 = report_table(ReportTable.BREAKDOWN, eval_dir=ws / "eval" / "metrics.parquet", k=5)
    assert md2 == md


def test_results_table(ws):
    md = report_table(ReportTable.RESULTS, workspace=ws)
    faf = next(line for line in md.splitlines() if line.startswith("| faf "))
    # K=1: AP_det = AP_f + 10 points; K=5: AP_det falls back to K=1, AP_f + 5 points
    assert faf == ("| faf | 74.8 | 64.8 | **32.2** | **22.2** | **17.5** | **7.5** | **41.5** | "
                   "31.5 | 74.8 | 69.8 | **32.2** | **27.2** | **17.5** | **12.5** | **41.5** | "
                   "**36.5** |")


@pytest.mark.parametrize("table", [ReportTable.RESULTS, ReportTable.BREAKDOWN])
def test_ci_report_is_the_plain_pivot_with_its_own_cells(ws, table):
    """results_ci / breakdown_ci reuse the plain report's pivot (written once): the same
    columns and rows; without intervals each cell is the plain value as text."""
    from reports.render import eval_tables, run_report

    plain, ci = load_report(table), load_report(table, ci=True)
    assert "AS cell" in plain.sql and "{cell} AS" not in plain.sql + ci.sql
    assert "printf" in ci.sql and "printf" not in plain.sql
    assert ci.title != plain.title and not ci.higher and plain.higher
    tables = eval_tables(workspace=ws)
    a = run_report(plain, tables, {"class": "car", "k": 1})
    b = run_report(ci, tables, {"class": "car", "k": 1})
    assert a.column_names == b.column_names and a.num_rows == b.num_rows == 3
    for ra, rb in zip(a.to_pylist(), b.to_pylist()):
        for col, v in ra.items():
            if col == "Method" or v is None:
                assert rb[col] == v
            else:
                digits = 2 if ("ADE" in col or "FDE" in col) else 1
                assert rb[col] == f"{v:.{digits}f}"


def test_simulated_methods_marked(ws):
    (ws / "detections").mkdir()
    (ws / "detections" / "sim.json").write_text(json.dumps(
        {"simulated": True, "config": {"method": "cp"}}))
    md = report_table(ReportTable.BREAKDOWN, workspace=ws)
    assert "| cp† |" in md and "| faf |" in md
    assert "† on simulated detections" in md


def test_report_errors(ws, tmp_path):
    with pytest.raises(FdInputError, match="no metrics for class 'truck'"):
        report_table(ReportTable.BREAKDOWN, workspace=ws, cls="truck")
    with pytest.raises(FdInputError, match="no metrics table"):
        (tmp_path / "empty").mkdir()
        report_table(ReportTable.BREAKDOWN, workspace=tmp_path / "empty")
    with pytest.raises(FdInputError, match="exactly one"):
        report_table(ReportTable.BREAKDOWN, workspace=ws, eval_dir=ws / "eval")


def test_directives_and_best():
    r = parse_report("x", "-- @title: T\n-- @lower: a | b\n-- @higher: c\n-- @decimals 3: a\n"
                     "SELECT 1")
    assert (r.title, r.lower, r.higher, r.digits("a"), r.digits("c")) == ("T", ("a", "b"),
                                                                          ("c",), 3, None)
    t = pa.table({"a": [1.0, 1.0, 2.0], "b": [None, 3.0, None], "c": [0.1, 0.5, 0.5]})
    assert best_rows(t, r) == {"a": {0, 1}, "c": {1, 2}}  # ties all marked; b has one value
    assert load_report(ReportTable.BREAKDOWN).lower[0] == "ADE@60"


# ----------------------------------------------------------------------------- fd query


def _query_ws(tmp_path) -> Path:
    w = tmp_path / "Q"
    for folder, files in {"samples": {"a": [1, 2], "b": [3]}, "predictions": {"m1": [10]},
                          "not-a-name": {"x": [0]}, "empty": {}}.items():
        (w / folder).mkdir(parents=True)
        for stem, vals in files.items():
            pq.write_table(pa.table({"v": vals}), w / folder / f"{stem}.parquet")
    (w / "eval").mkdir()
    pq.write_table(pa.table({"metric": ["AP_f"], "value": [0.5]}), w / "eval" / "metrics.parquet")
    pq.write_table(pa.table({"v": [7]}), w / "train_log.parquet")
    (w / "eval" / "evaluate.json").write_text("{}")
    return w


def test_workspace_views(tmp_path):
    w = _query_ws(tmp_path)
    assert sorted(workspace_tables(w)) == ["metrics", "predictions", "samples", "train_log"]
    out = query_workspace(w, "SELECT sum(v) AS s, count(*) AS n FROM samples",
                          OutputFormat.JSON)
    assert json.loads(out) == [{"s": 6, "n": 3}]
    assert query_workspace(w, "WITH t AS (SELECT * FROM metrics) SELECT metric, value FROM t",
                           OutputFormat.CSV) == "metric,value\nAP_f,0.5\n"
    assert query_workspace(w, "select v from train_log") == "| v |\n|---|\n| 7 |\n"


@pytest.mark.parametrize("sql,msg", [
    ("DROP VIEW samples", "only SELECT"),
    ("CREATE TABLE t AS SELECT 1", "only SELECT"),
    ("COPY samples TO 'x.csv'", "only SELECT"),
    ("SET enable_external_access = true", "only SELECT"),
    ("SELECT 1; SELECT 2", "exactly one"),
    ("SELEC 1", "bad SQL"),
    ("SELECT * FROM nope", "query failed"),
    ("SELECT * FROM read_csv('/etc/passwd')", "query failed"),
])
def test_query_rejects(tmp_path, sql, msg):
    w = _query_ws(tmp_path)
    with pytest.raises(FdInputError, match=msg):
        query_workspace(w, sql)


def test_query_cannot_read_other_files(tmp_path):
    w = _query_ws(tmp_path)
    other = tmp_path / "secret.parquet"
    pq.write_table(pa.table({"s": [1]}), other)
    with pytest.raises(FdInputError, match="query failed"):
        query_workspace(w, f"SELECT * FROM read_parquet('{other}')")


def test_cli_query_and_report(tmp_path, ws, capsys):
    w = _query_ws(tmp_path)
    assert tiny.exit_code(["query", "--workspace", str(w), "SELECT count(*) AS n FROM samples",
                 "--format", "csv"]) == 0
    assert capsys.readouterr().out == "n\n3\n"
    assert tiny.exit_code(["query", "--workspace", str(w), "DELETE FROM samples"]) == 2
    assert "only SELECT" in capsys.readouterr().err
    out = tmp_path / "t.md"
    assert tiny.exit_code(["report", "--table", "breakdown", "--workspace", str(ws), "--out",
                 str(out)]) == 0
    assert out.read_text() == BREAKDOWN_MD
    assert tiny.exit_code(["report", "--table", "nope", "--workspace", str(ws)]) == 2
    assert tiny.exit_code(["report", "--workspace", str(ws)]) == 2


def test_report_noise_option_is_gone(tmp_path, ws, capfd):
    """`--noise` was dead (it changed nothing): an old command line gets typer's own one
    line, exit 2, and writes nothing."""
    out = tmp_path / "t.md"
    r = tiny.run_main(capfd, "report", "--table", "ablation", "--workspace", ws, "--noise",
                      "x", "--out", out)
    assert r.returncode == 2 and r.stdout == ""
    assert "No such option: --noise" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()
    with pytest.raises(TypeError):
        report_table(ReportTable.ABLATION, workspace=ws, noise="x")


# ----------------------------------------------------------------------------- plots


def test_interpolated_precision_exact():
    """The curve AP integrates: np.interp over the operating points (no max-precision
    envelope), equal scores one point, 0 beyond the last recall."""
    # ranks: TP, FP, TP, FP with 4 positives → last point recall 0.5 at precision 0.5
    p = interpolated_precision(np.array([1, 1, 2, 2.0]), np.array([1, 2, 3, 4.0]), 4)
    assert p[0] == 1.0 and p[50] == pytest.approx(0.5) and p[51] == 0.0
    # TP, TP, TP, FP; the last two share a score: points (0.25, 1), (0.5, 1), (0.75, 0.75)
    p = interpolated_precision(np.array([1, 2, 3, 3.0]), np.array([1, 2, 3, 4.0]), 4,
                               np.array([0.9, 0.8, 0.7, 0.7]))
    assert p[0] == 1.0 and p[50] == 1.0 and p[60] == pytest.approx(0.9)
    assert p[75] == pytest.approx(0.75) and p[76] == 0.0  # an envelope would keep 1.0 … 0.75
    assert interpolated_precision(np.array([]), np.array([]), 3).sum() == 0


def _matches_ws(tmp_path) -> Path:
    w = tmp_path / "P"
    (w / "eval").mkdir(parents=True)
    rng = np.random.default_rng(0)
    rows = []
    for method, good in (("a", 0.8), ("b", 0.4)):
        for th in (0.5, 1.0, 2.0, 4.0):
            for i in range(60):
                sub = ("static", "linear", "nonlinear")[i % 3]
                tp = bool(rng.random() < good)
                rows.append({"method": method, "sample_token": f"s{i % 5}", "detection_id": i,
                             "class": "car", "k": 1, "threshold_m": th,
                             "final_threshold_m": 2 * th, "hypothesis": 0,
                             "detection_score": float(1 - i / 60), "forecast_score": 0.5,
                             "instance_token": f"g{i}" if tp else None, "tp_det": tp,
                             "tp_f": tp and i % 2 == 0, "ignored": False, "ade_m": 0.1,
                             "fde_m": 0.2, "pred_subclass": sub, "gt_subclass": sub if tp else None})
    pq.write_table(pa.Table.from_pylist(rows, schema=MATCHES), w / "eval" / "matches.parquet")
    pq.write_table(pa.Table.from_pylist(metric_rows(), schema=METRICS), w / "eval" / "metrics.parquet")
    (w / "eval" / "evaluate.json").write_text(json.dumps({"summary": {"ground_truth": {"car": {
        "positives": {"all": 60, "static": 20, "linear": 20, "nonlinear": 20}}}}}))
    return w


def test_plot_pr(tmp_path):
    w = _matches_ws(tmp_path)
    path = plot_pr(workspace=w)
    assert path == w / "eval" / "pr_car_k1.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000
    path2 = plot_pr(eval_dir=w / "eval", threshold_m=2.0, methods=["a"], out=tmp_path / "x.png")
    assert path2.stat().st_size > 10_000
    with pytest.raises(FdInputError, match="unknown method"):
        plot_pr(workspace=w, methods=["zzz"])
    with pytest.raises(FdInputError, match="threshold 3.0"):
        plot_pr(workspace=w, threshold_m=3.0)


def test_plot_bev_real_scene(real_workspace, tmp_path):
    w = shutil.copytree(real_workspace, tmp_path / "real")  # the session's workspace stays as made
    write_simdet(w)
    write_baselines(w, "simdet", [Baseline.CV, Baseline.CP_STATIC])
    token = query_workspace(w, "SELECT sample_token FROM samples WHERE frame_idx = 10",
                            OutputFormat.CSV).splitlines()[1]
    path = plot_bev(w, token, methods=["simdet+cv", "simdet+cp-static"])
    assert path == w / "plots" / f"bev_{token}.png" and path.stat().st_size > 50_000
    with pytest.raises(FdInputError, match="not in"):
        plot_bev(w, "nope")


def _pred_rows(method: str, det: int, hyp: int, score: float, fscore: float) -> list[dict]:
    return [{"method": method, "sample_token": "s0f1", "detection_id": det, "hypothesis": hyp,
             "step": s, "class": "car", "x_m": float(det + s), "y_m": float(hyp), "z_m": 0.0,
             "w_m": 1.9, "l_m": 4.5, "h_m": 1.6, "yaw_rad": 0.0, "vx_mps": None, "vy_mps": None,
             "detection_score": score, "forecast_score": fscore} for s in range(7)]


def test_bev_forecasts_top_hypothesis_and_empty_selections():
    """Detection 0: hypothesis 1 has the higher forecast score → top; detection 1 scores
    below min_score → not drawn; detection 2's two hypotheses tie → the lower index tops."""
    from reports.plots import bev_forecasts

    rows = (_pred_rows("m", 0, 0, 0.9, 0.4) + _pred_rows("m", 0, 1, 0.9, 0.6)
            + _pred_rows("m", 1, 0, 0.2, 0.2) + _pred_rows("m", 2, 0, 0.5, 0.5)
            + _pred_rows("m", 2, 1, 0.5, 0.5) + _pred_rows("other", 0, 0, 0.9, 0.9))
    preds = pa.Table.from_pylist(rows, schema=PREDICTIONS)
    tops, others = bev_forecasts(preds, "m", 0.3)
    key = lambda t: sorted(set(zip(t["detection_id"].to_pylist(), t["hypothesis"].to_pylist())))
    assert key(tops) == [(0, 1), (2, 0)] and key(others) == [(0, 0), (2, 1)]
    assert tops.num_rows == 14 and others.num_rows == 14
    # nothing scores ≥ 0.95 (a short learned run): empty, typed, no error (was ArrowTypeError)
    tops, others = bev_forecasts(preds, "m", 0.95)
    assert tops.num_rows == others.num_rows == 0 and tops.schema.equals(preds.schema)


@pytest.fixture(scope="module")
def bev_toy(tmp_path_factory) -> Path:
    """A toy workspace with every kind of method fd draws: simulated detections + baselines,
    tracks + baselines, and a learned model's predictions whose detection scores all lie below
    the plot's 0.3 (as a short training run's do: the crash's cause was that empty selection;
    `test_model_train.py` draws real FutureDet / FaF* / detector+cv runs)."""
    from toyworld import make_toy_workspace

    from baselines.tracking import write_tracks

    w = make_toy_workspace(tmp_path_factory.mktemp("bev") / "ws", frames=4, cars=3,
                           pedestrians=1, extent_m=8)
    write_simdet(w)
    write_baselines(w, "simdet", [Baseline.CV, Baseline.CV_MULTI])
    write_tracks(w, "simdet")
    write_baselines(w, None, [Baseline.CV], tracks="simdet-track")
    rows = [r | {"method": "futuredet"} for d in range(3) for h in range(2)
            for r in _pred_rows("futuredet", d, h, 0.1 + 0.05 * d, 0.1)]
    learned = pa.Table.from_pylist(rows, schema=PREDICTIONS)
    pq.write_table(learned, w / "predictions" / "futuredet.parquet")
    return w


@pytest.mark.parametrize("methods", [None, ["simdet+cv"], ["simdet+cv-multi"],
                                     ["simdet-track+cv"], ["futuredet"]])
def test_plot_bev_every_method_kind(bev_toy, tmp_path, methods):
    out = tmp_path / "bev.png"
    path = plot_bev(bev_toy, "s0f1", methods=methods, out=out)
    assert path == out and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_plot_bev_learned_method_and_min_score(bev_toy, tmp_path, capsys):
    """`fd report --plot bev` of a learned method: a PNG, exit 0 (was a 40-line traceback)."""
    for extra in ([], ["--min-score", "0"]):
        out = tmp_path / f"bev{len(extra)}.png"
        assert tiny.exit_code(["report", "--plot", "bev", "--workspace", str(bev_toy), "--sample", "s0f1",
                     "--method", "futuredet", "--out", str(out), *extra]) == 0
        assert out.stat().st_size > 10_000
    assert "Traceback" not in capsys.readouterr().err
