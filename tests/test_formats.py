"""nuscenes-json / futuredet-json import and nuscenes-json export."""

from __future__ import annotations

import json

import numpy as np
import pytest
from evaluate_fixtures import Pred, line, predictions_table, samples_table

from pipeline.errors import FdInputError
from pipeline.formats import (
    read_futuredet_json,
    read_nuscenes_json,
    to_nuscenes_json,
    yaw_to_quaternion,
)
from pipeline.geometry import yaw_from_quaternion
from pipeline.io import read_table, write_parquet_atomic


def _box(token, x, y, yaw, name="car", score=0.5, **kw):
    q = yaw_to_quaternion(np.array([yaw]))[0].tolist()
    return dict(sample_token=token, translation=[x, y, 1.0], size=[1.9, 4.5, 1.6], rotation=q,
                velocity=[1.0, -2.0], detection_name=name, detection_score=score,
                attribute_name="", **kw)


def test_quaternion_round_trip():
    yaw = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    q = yaw_to_quaternion(yaw)
    assert np.allclose(yaw_from_quaternion(*q.T), yaw, atol=1e-12)


def test_nuscenes_json_import(tmp_path):
    doc = {"meta": {}, "results": {
        "s0000": [_box("s0000", 1.0, 2.0, 0.3, score=0.9), _box("s0000", 5, 5, 0, name="truck"),
                  _box("s0000", 3.0, 4.0, -0.2, name="pedestrian", score=0.4)],
        "s0001": []}}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    table, summary = read_nuscenes_json(path, "cp")
    assert summary["skipped_classes"] == {"truck": 1}
    rows = table.to_pylist()
    assert [r["class"] for r in rows] == ["car", "pedestrian"]
    assert [r["detection_id"] for r in rows] == [0, 2]
    assert rows[0]["x_m"] == 1.0 and rows[0]["w_m"] == 1.9 and rows[0]["l_m"] == 4.5
    assert rows[0]["yaw_rad"] == pytest.approx(0.3, abs=1e-12)
    assert rows[0]["vx_mps"] == 1.0 and rows[0]["score"] == 0.9 and rows[0]["method"] == "cp"


def test_nuscenes_json_bad_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(FdInputError, match="not valid JSON"):
        read_nuscenes_json(path, "m")
    path.write_text(json.dumps({"results": {"s": [{"detection_name": "car"}]}}))
    with pytest.raises(FdInputError, match="bad box"):
        read_nuscenes_json(path, "m")


def test_futuredet_json_import_groups_hypotheses(tmp_path):
    def forecast(token, x, fid, fscore, dx):
        b = _box(token, x, 0.0, 0.0, score=0.8, forecast_id=fid, forecast_score=fscore)
        b["forecast_boxes"] = [_box(token, x + dx * k, 0.0, 0.0) for k in range(7)]
        return b

    doc = {"results": {"s0000": [forecast("s0000", 0, 7, 0.2, 1.0), forecast("s0000", 0, 7, 0.6, 2.0),
                                 forecast("s0000", 10, 8, 0.5, 0.0)]}}
    path = tmp_path / "f.json"
    path.write_text(json.dumps(doc))
    table, summary = read_futuredet_json(path, "fd")
    assert summary["steps"] == 7 and table.num_rows == 21
    rows = [r for r in table.to_pylist() if r["step"] == 6]
    got = sorted((r["detection_id"], r["hypothesis"], r["x_m"], r["forecast_score"]) for r in rows)
    # forecast_id 7 → detection 0 with two hypotheses, ranked by forecast score
    assert got == [(0, 0, 12.0, 0.6), (0, 1, 6.0, 0.2), (1, 0, 10.0, 0.5)]


def test_export_then_import_round_trip_and_cap():
    preds = [Pred(0, i, line(float(i), 0.0), 0.001 * i, v=(1.0, 0.0)) for i in range(520)]
    preds.append(Pred(1, 0, line(3.0, 3.0), 0.7, hyp=1, fscore=0.1))
    preds.append(Pred(1, 0, line(9.0, 9.0), 0.7, hyp=0, fscore=0.9))
    table = predictions_table(preds)
    doc = to_nuscenes_json(table, ["s0000", "s0001", "s0002"])
    assert set(doc["results"]) == {"s0000", "s0001", "s0002"}
    assert doc["results"]["s0002"] == []
    assert len(doc["results"]["s0000"]) == 500
    assert min(b["detection_score"] for b in doc["results"]["s0000"]) == pytest.approx(0.02)
    (only,) = doc["results"]["s0001"]
    assert only["translation"][:2] == [9.0, 9.0]  # the rank-0 hypothesis (forecast score)
    with pytest.raises(FdInputError, match="not in the split"):
        to_nuscenes_json(table, ["s0000"])


def test_cli_import_export(tmp_path):
    from typer.testing import CliRunner

    from fd.cli import app, main

    ws = tmp_path / "ws"
    write_parquet_atomic(samples_table(2), ws / "samples" / "x.parquet")
    doc = {"meta": {}, "results": {"s0000": [_box("s0000", 1.0, 2.0, 0.3)], "s0001": []}}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    runner = CliRunner()
    r = runner.invoke(app, ["import", str(path), "--format", "nuscenes-json", "--method", "cp",
                            "--data", str(ws)])
    assert r.exit_code == 0, r.output
    det = read_table(ws / "detections" / "cp.parquet")
    assert det.num_rows == 1
    out = tmp_path / "out.json"
    r = runner.invoke(app, ["export", "--data", str(ws), "--predictions",
                            str(ws / "detections"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    back = json.loads(out.read_text())["results"]
    assert set(back) == {"s0000", "s0001"}
    assert back["s0000"][0]["translation"] == [1.0, 2.0, 1.0]
    assert back["s0000"][0]["rotation"] == pytest.approx(doc["results"]["s0000"][0]["rotation"])
    # unknown sample tokens: exit 2, nothing written
    doc["results"]["zzz"] = []
    doc["results"]["zzz"].append(_box("zzz", 0, 0, 0))
    path.write_text(json.dumps(doc))
    with pytest.raises(SystemExit) as e:
        main(["import", str(path), "--format", "nuscenes-json", "--method", "x", "--data",
              str(ws)])
    assert e.value.code == 2
    assert not (ws / "detections" / "x.parquet").exists()
