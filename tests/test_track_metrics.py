"""Tracking metrics (baselines/track_metrics.py, `fd export --format nuscenes-tracking`,
`fd evaluate-tracks`): ground truth as tracks scores AMOTA 1 on the real scene; simulated
tracks score exactly what a direct nuscenes-devkit TrackingEval run on the exported JSON gives;
bad input is one line, exit 2, nothing written."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
import tiny

from baselines.track_metrics import (
    METRIC_NAMES,
    check_tracks,
    evaluate_tracks,
    tracking_submission,
)
from baselines.tracking import TRACKS, write_tracks
from pipeline.errors import FdInputError
from pipeline.io import read_table, write_parquet_atomic
from pipeline.simdet import write_simdet


def run(argv, capsys) -> tuple[int, str]:
    return tiny.code_and_err(capsys, *argv)


files = tiny.files
@pytest.fixture(scope="module")
def ws(real_workspace, tmp_path_factory):
    w = shutil.copytree(real_workspace, tmp_path_factory.mktemp("trk") / "real")
    write_simdet(w)
    write_tracks(w, "simdet")
    return w


def _gt_as_tracks(w) -> pa.Table:
    """Every step-0 ground-truth box of fd's classes that the devkit keeps (a LiDAR or radar
    point in it) as a tracked box, its instance its track."""
    tr = read_table(w / "gt_tracks")
    tr = tr.filter(pc.greater(pc.add(tr.column("num_lidar_pts"), tr.column("num_radar_pts")), 0))
    bx = read_table(w / "gt_boxes")
    bx = bx.filter(pc.equal(bx.column("step"), 0))
    j = tr.select(["sample_token", "instance_token", "class"]).join(
        bx, ["sample_token", "instance_token"], join_type="inner")
    n = j.num_rows
    inst = pc.dictionary_encode(j.column("instance_token")).combine_chunks().indices
    cols = {"method": pa.array(["gt"] * n), "sample_token": j.column("sample_token"),
            "detection_id": pa.array(np.arange(n)), "class": j.column("class"),
            **{c: pc.fill_null(j.column(c), 0.0) for c in ("x_m", "y_m", "z_m", "w_m", "l_m",
                                                            "h_m", "yaw_rad", "vx_mps",
                                                            "vy_mps")},
            "score": pa.array(np.ones(n)), "track_id": pc.cast(inst, pa.int64()),
            "track_index": pa.array(np.zeros(n, np.int32)),
            "age_frames": pa.array(np.zeros(n, np.int32)),
            "gap_frames": pa.array(np.zeros(n, np.int16))}
    return pa.table(cols).cast(TRACKS)


def _value(metrics: pa.Table, method: str, cls: str, metric: str) -> float:
    rows = [r["value"] for r in metrics.to_pylist()
            if (r["method"], r["class"], r["metric"]) == (method, cls, metric)]
    assert len(rows) == 1
    return rows[0]


def test_ground_truth_as_tracks_scores_amota_1(ws):
    m, summary = evaluate_tracks(_gt_as_tracks(ws), read_table(ws / "samples"),
                                 read_table(ws / "gt_tracks"), read_table(ws / "gt_boxes"),
                                 "mini_val")
    for cls in ("car", "pedestrian", "mean"):
        assert _value(m, "gt", cls, "AMOTA") == pytest.approx(1.0, abs=1e-12)
        assert _value(m, "gt", cls, "MOTA") == pytest.approx(1.0, abs=1e-12)
        assert _value(m, "gt", cls, "recall") == pytest.approx(1.0, abs=1e-12)
        assert _value(m, "gt", cls, "IDS") == 0 and _value(m, "gt", cls, "FRAG") == 0
        assert _value(m, "gt", cls, "AMOTP") == pytest.approx(0.0, abs=1e-5)  # float rounding
    assert summary["gt"]["amota"] == pytest.approx(1.0)
    assert set(m.column("subclass").to_pylist()) == {"all"} and m.column("k").null_count == \
        m.num_rows


@pytest.mark.slow
def test_simulated_tracks_equal_a_direct_devkit_run(ws, real_root, tmp_path, capsys):
    """`fd export --format nuscenes-tracking` → the devkit's TrackingEval on the real scene's
    database, against `fd evaluate-tracks` on fd's tables: every metric of both classes equal
    to 1e-6, and the tracks are not perfect (the comparison is not of trivial values)."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.tracking.evaluate import TrackingEval

    sub = tmp_path / "tracking.json"
    code, err = run(["export", "--format", "nuscenes-tracking", "--data", ws, "--predictions",
                     ws / "tracks" / "simdet-track.parquet", "--split", "mini_val", "--out",
                     sub], capsys)
    assert code == 0, err
    doc = json.loads(sub.read_text())
    box = next(b for v in doc["results"].values() for b in v)
    assert set(box) == {"sample_token", "translation", "size", "rotation", "velocity",
                        "tracking_id", "tracking_name", "tracking_score"}
    cfg = config_factory("tracking_nips_2019")
    cfg.class_names = ["car", "pedestrian"]
    ev = TrackingEval(cfg, str(sub), "mini_val", str(tmp_path / "devkit"), "v1.0-mini",
                      str(real_root), verbose=False)
    ref, _ = ev.evaluate()
    out = tmp_path / "eval"
    code, err = run(["evaluate-tracks", "--data", ws, "--tracks", "simdet-track", "--split",
                     "mini_val", "--out", out], capsys)
    assert code == 0, err
    mine = read_table(out / "tracking_metrics.parquet")
    compared = 0
    for name, label in METRIC_NAMES.items():
        for cls in ("car", "pedestrian"):
            a, b = _value(mine, "simdet-track", cls, label), ref.label_metrics[name][cls]
            assert (np.isnan(a) and np.isnan(b)) or abs(a - b) <= 1e-6, (name, cls, a, b)
            compared += 1
        assert abs(_value(mine, "simdet-track", "mean", label)
                   - ref.compute_metric(name, "all")) <= 1e-6
    assert compared == 2 * len(METRIC_NAMES)
    assert 0.3 < _value(mine, "simdet-track", "car", "AMOTA") < 0.99
    assert _value(mine, "simdet-track", "car", "IDS") > 0
    # fd query reads it beside the forecasting metrics
    sql = "SELECT count(*) AS n FROM tracking_metrics WHERE metric = 'AMOTA'"
    code, err = run(["query", "-w", out, sql], capsys)
    assert code == 0, err


def test_submission_lists_every_sample_and_caps_500():
    rows = 502
    t = pa.table({"method": ["m"] * rows, "sample_token": ["a"] * rows,
                  "detection_id": pa.array(np.arange(rows)), "class": ["car"] * rows,
                  **{c: pa.array(np.zeros(rows)) for c in ("x_m", "y_m", "z_m", "w_m", "l_m",
                                                            "h_m", "yaw_rad", "vx_mps",
                                                            "vy_mps")},
                  "score": pa.array(np.linspace(0, 1, rows)),
                  "track_id": pa.array(np.arange(rows)),
                  "track_index": pa.array(np.zeros(rows, np.int32)),
                  "age_frames": pa.array(np.zeros(rows, np.int32)),
                  "gap_frames": pa.array(np.zeros(rows, np.int16))}).cast(TRACKS)
    doc = tracking_submission(t, ["a", "b"])
    assert doc["results"]["b"] == [] and len(doc["results"]["a"]) == 500
    top = doc["results"]["a"][0]
    assert top["tracking_id"] == "501" and top["tracking_score"] == 1.0
    assert top["rotation"] == [1.0, 0.0, 0.0, 0.0]
    with pytest.raises(FdInputError, match="not in the split"):
        tracking_submission(t, ["b"])
    with pytest.raises(FdInputError, match="not a tracks table"):
        check_tracks(t.drop_columns(["track_id"]))
    with pytest.raises(FdInputError, match="without a track_id"):
        check_tracks(t.set_column(t.schema.get_field_index("track_id"), "track_id",
                                  pa.nulls(rows, pa.int64())))


@pytest.mark.parametrize("case", ["export-detections", "export-no-track-id",
                                  "evaluate-detections", "evaluate-unknown", "import-tracking"])
def test_bad_input_one_line_nothing_written(case, ws, capsys, tmp_path):
    tracks = read_table(ws / "tracks" / "simdet-track.parquet")
    write_parquet_atomic(tracks.set_column(tracks.schema.get_field_index("track_id"), "track_id",
                                           pa.nulls(tracks.num_rows, pa.int64())),
                         tmp_path / "null_ids.parquet")
    det = ws / "detections" / "simdet.parquet"
    out = tmp_path / "out"
    argv = {
        "export-detections": ["export", "--format", "nuscenes-tracking", "--data", ws,
                              "--predictions", det, "--split", "mini_val", "--out",
                              out / "x.json"],
        "export-no-track-id": ["export", "--format", "nuscenes-tracking", "--data", ws,
                               "--predictions", tmp_path / "null_ids.parquet", "--split",
                               "mini_val", "--out", out / "x.json"],
        "evaluate-detections": ["evaluate-tracks", "--data", ws, "--tracks", str(det),
                                "--split", "mini_val", "--out", out],
        "evaluate-unknown": ["evaluate-tracks", "--data", ws, "--tracks", "nope", "--split",
                             "mini_val", "--out", out],
        "import-tracking": ["import", str(tmp_path / "x.json"), "--format", "nuscenes-tracking",
                            "--method", "m", "--data", ws],
    }[case]
    (tmp_path / "x.json").write_text("{}")
    before = files(ws), files(tmp_path)
    code, err = run(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fd: error: "), err
    assert (files(ws), files(tmp_path)) == before
