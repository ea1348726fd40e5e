"""Baselines cp / cp-static / cv on hand-built detections with exact expected boxes."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from baselines.constant import (
    Baseline,
    BaselineConfig,
    parse_baselines,
    run_baselines,
    write_baselines,
)
from pipeline.errors import FdInputError
from pipeline.keyframes import keyframe_offsets, next_indices
from pipeline.schemas import DETECTIONS, NUM_STEPS, PREDICTIONS, SAMPLES


def make_samples(scenes: dict[str, list[float]], split: str = "val") -> pa.Table:
    """{scene: [keyframe times in s]} → SAMPLES table (tokens `<scene>-<frame>`)."""
    rows = []
    for scene, times in scenes.items():
        for i, t in enumerate(times):
            rows.append({
                "sample_token": f"{scene}-{i}", "scene_token": scene, "scene_name": scene,
                "split": split, "timestamp_us": round(t * 1e6), "frame_idx": i,
                "prev_token": f"{scene}-{i - 1}" if i else "",
                "next_token": f"{scene}-{i + 1}" if i + 1 < len(times) else "",
                "lidar_token": f"l{scene}{i}", "lidar_path": f"samples/LIDAR_TOP/{scene}{i}.bin",
                **{c: 0.0 for c in ("ego_x_m", "ego_y_m", "ego_z_m", "ego_qx", "ego_qy", "ego_qz",
                                    "ego_yaw_rad", "lidar_x_m", "lidar_y_m", "lidar_z_m",
                                    "lidar_qx", "lidar_qy", "lidar_qz")},
                "ego_qw": 1.0, "lidar_qw": 1.0,
                "lidar_to_global": list(np.eye(4).reshape(16)), "num_sweeps": 1,
                "num_missing_sweeps": 0,
            })
    return pa.Table.from_pylist(rows, schema=SAMPLES)


def make_dets(rows: list[dict]) -> pa.Table:
    base = {"method": "det", "detection_id": 0, "class": "car", "x_m": 0.0, "y_m": 0.0,
            "z_m": 1.0, "w_m": 2.0, "l_m": 4.0, "h_m": 1.5, "yaw_rad": 0.0, "vx_mps": 0.0,
            "vy_mps": 0.0, "score": 0.5}
    return pa.Table.from_pylist([{**base, **r} for r in rows], schema=DETECTIONS)


# scene A: irregular real keyframe times, 3 keyframes; scene B: 8 regular keyframes
SCENES = {"A": [10.0, 10.5, 11.02], "B": [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5]}


def offsets(samples: pa.Table, step_s: float = 0.5) -> tuple[list, np.ndarray, np.ndarray]:
    """(tokens, dt_s (M, 7), real (M, 7)) of a SAMPLES table via pipeline.keyframes."""
    tokens = samples.column("sample_token").to_pylist()
    nxt = next_indices(tokens, samples.column("next_token").to_pylist())
    return (tokens, *keyframe_offsets(nxt, samples.column("timestamp_us").to_numpy(), 6,
                                      step_s))


def test_keyframe_offsets_real_and_fallback():
    tokens, dt, real = offsets(make_samples(SCENES))
    i = list(tokens).index("A-0")
    np.testing.assert_allclose(dt[i], [0, 0.5, 1.02, 1.5, 2.0, 2.5, 3.0])
    assert real[i].tolist() == [True, True, True, False, False, False, False]
    j = list(tokens).index("A-1")
    np.testing.assert_allclose(dt[j, :3], [0, 0.52, 1.0])
    k = list(tokens).index("B-1")
    np.testing.assert_allclose(dt[k], 0.5 * np.arange(7))
    assert real[k].all()
    assert not real[list(tokens).index("B-2"), 6]
    # the fallback is the given step; rows in any order give the same offsets per token
    samples = make_samples(SCENES)
    _, dt2, _ = offsets(samples.take(pa.array(np.arange(samples.num_rows)[::-1])), step_s=0.25)
    assert dt2[len(tokens) - 1 - i].tolist() == [0, 0.5, 1.02, 0.75, 1.0, 1.25, 1.5]


def test_cv_fallback_dt_is_configurable():
    """Scene A ends after 1.02 s: steps 3 … 6 of a 2 m/s CV forecast use fallback_dt_s · k."""
    det = make_dets([{"sample_token": "A-0", "vx_mps": 2.0}])
    p = run_baselines(det, make_samples(SCENES), [Baseline.CV], BaselineConfig(fallback_dt_s=0.4))
    np.testing.assert_allclose(p.column("x_m").to_numpy(),
                               2.0 * np.array([0, 0.5, 1.02, 1.2, 1.6, 2.0, 2.4]), atol=1e-12)


def test_cv_uses_real_time_offsets():
    det = make_dets([{"sample_token": "A-0", "x_m": 100.0, "y_m": -5.0, "vx_mps": 2.0,
                      "vy_mps": -1.0, "score": 0.7}])
    p = run_baselines(det, make_samples(SCENES), [Baseline.CV])
    assert p.schema.equals(PREDICTIONS)
    assert p.num_rows == NUM_STEPS
    dt = np.array([0, 0.5, 1.02, 1.5, 2.0, 2.5, 3.0])
    np.testing.assert_allclose(p.column("x_m").to_numpy(), 100.0 + 2.0 * dt, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p.column("y_m").to_numpy(), -5.0 - 1.0 * dt, rtol=0, atol=1e-12)
    assert p.column("step").to_pylist() == list(range(7))
    assert set(p.column("method").to_pylist()) == {"det+cv"}
    assert set(p.column("hypothesis").to_pylist()) == {0}
    assert set(p.column("detection_score").to_pylist()) == {0.7}
    assert set(p.column("forecast_score").to_pylist()) == {0.7}
    assert set(p.column("vx_mps").to_pylist()) == {2.0}
    for c in ("z_m", "w_m", "l_m", "h_m", "yaw_rad"):
        assert len(set(p.column(c).to_pylist())) == 1


def test_cv_multi_five_scaled_velocities_ranked_in_order():
    det = make_dets([{"sample_token": "B-0", "x_m": 1.0, "vx_mps": 2.0, "vy_mps": -1.0,
                      "score": 0.7}])
    p = run_baselines(det, make_samples(SCENES), [Baseline.CV, Baseline.CV_MULTI])
    multi = p.filter(pa.compute.equal(p.column("method"), "det+cv-multi"))
    assert multi.num_rows == 5 * NUM_STEPS
    assert multi.column("hypothesis").to_pylist() == [h for h in range(5) for _ in range(7)]
    x = np.asarray(multi.column("x_m").to_pylist()).reshape(5, 7)
    y = np.asarray(multi.column("y_m").to_pylist()).reshape(5, 7)
    # step 6 is 3 s ahead: 1 + 2 m/s · scale · 3 s; hypotheses in the order 1.0, 1.2, 1.4, 0.8, 0.6
    np.testing.assert_allclose(x[:, 6], [7.0, 8.2, 9.4, 5.8, 4.6], rtol=0, atol=1e-12)
    np.testing.assert_allclose(y[:, 6], [-3.0, -3.6, -4.2, -2.4, -1.8], rtol=0, atol=1e-12)
    assert np.all(x[:, 0] == 1.0)  # step 0 is the detection itself
    assert set(multi.column("forecast_score").to_pylist()) == {0.7}  # ties rank by hypothesis
    cv = p.filter(pa.compute.equal(p.column("method"), "det+cv"))
    np.testing.assert_array_equal(cv.column("x_m").to_numpy(), x[0])  # K = 1 is cv
    assert parse_baselines("cv-multi") == [Baseline.CV_MULTI]


def test_cp_repeats_box_and_null_velocity_is_zero():
    det = make_dets([{"sample_token": "B-3", "x_m": 1.0, "y_m": 2.0, "vx_mps": None,
                      "vy_mps": None}])
    p = run_baselines(det, make_samples(SCENES), [Baseline.CP, Baseline.CV])
    for m in ("det+cp", "det+cv"):
        rows = p.filter(pa.compute.equal(p.column("method"), m))
        assert rows.column("x_m").to_pylist() == [1.0] * 7
        assert rows.column("y_m").to_pylist() == [2.0] * 7
        assert rows.column("vx_mps").to_pylist() == [0.0] * 7


def test_cp_static_keeps_only_stationary():
    # over Δt6 = 3 s: 4 m car along its heading at 1.2 m/s → moves 3.6 m < 4 m → overlaps;
    # at 1.4 m/s → 4.2 m → no overlap; pedestrian (l = 0.7 m) at 0.3 m/s → 0.9 m → dropped.
    det = make_dets([
        {"sample_token": "B-0", "detection_id": 0, "vx_mps": 1.2},
        {"sample_token": "B-0", "detection_id": 1, "vx_mps": 1.4},
        {"sample_token": "B-0", "detection_id": 2, "vx_mps": 0.0, "vy_mps": 0.0},
        {"sample_token": "B-0", "detection_id": 3, "class": "pedestrian", "w_m": 0.7,
         "l_m": 0.7, "vx_mps": 0.3},
        {"sample_token": "B-0", "detection_id": 4, "class": "pedestrian", "w_m": 0.7,
         "l_m": 0.7, "vy_mps": 0.2},
    ])
    p = run_baselines(det, make_samples(SCENES), [Baseline.CP_STATIC])
    assert sorted(set(p.column("detection_id").to_pylist())) == [0, 2, 4]
    assert set(p.column("method").to_pylist()) == {"det+cp-static"}
    # stationary forecast: the current box at every step
    assert p.filter(pa.compute.equal(p.column("detection_id"), 0)).column("x_m").to_pylist() \
        == [0.0] * 7
    # a stricter rule drops the 1.2 m/s car (IoU of the 3.6 m shift: 0.4/7.6 ≈ 0.053) and the
    # 0.2 m/s pedestrian (0.6 m shift: 0.07/0.91 ≈ 0.077)
    p2 = run_baselines(det, make_samples(SCENES), [Baseline.CP_STATIC],
                       BaselineConfig(static_min_iou=0.06))
    assert sorted(set(p2.column("detection_id").to_pylist())) == [2, 4]
    p3 = run_baselines(det, make_samples(SCENES), [Baseline.CP_STATIC],
                       BaselineConfig(static_min_iou=0.1))
    assert sorted(set(p3.column("detection_id").to_pylist())) == [2]


def test_all_methods_sorted_and_complete():
    det = make_dets([{"sample_token": "B-1", "detection_id": i, "vx_mps": float(i)}
                     for i in range(3)])
    p = run_baselines(det, make_samples(SCENES), parse_baselines("cv,cp,cp-static"))
    assert sorted(set(p.column("method").to_pylist())) == ["det+cp", "det+cp-static", "det+cv"]
    assert p.num_rows == 7 * (3 + 3 + 2)  # cp-static drops the 2 m/s car (6 m in 3 s)
    keys = list(zip(*(p.column(c).to_pylist() for c in
                      ("method", "sample_token", "detection_id", "step"))))
    assert keys == sorted(keys)


def test_errors():
    with pytest.raises(FdInputError, match="not in the samples"):
        run_baselines(make_dets([{"sample_token": "Z-0"}]), make_samples(SCENES), [Baseline.CP])
    with pytest.raises(FdInputError, match="unknown baseline"):
        parse_baselines("cp,faf")
    with pytest.raises(FdInputError, match="missing column"):
        run_baselines(make_dets([{"sample_token": "A-0"}]).drop_columns(["score"]),
                      make_samples(SCENES), [Baseline.CP])


def test_empty_detections():
    p = run_baselines(DETECTIONS.empty_table(), make_samples(SCENES), [Baseline.CV])
    assert p.num_rows == 0 and p.schema.equals(PREDICTIONS)


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-1e4, 1e4), vx=st.floats(-30, 30), vy=st.floats(-30, 30),
       frame=st.integers(0, 7))
def test_cv_displacement_is_velocity_times_offset(x, vx, vy, frame):
    samples = make_samples(SCENES)
    det = make_dets([{"sample_token": f"B-{frame}", "x_m": x, "vx_mps": vx, "vy_mps": vy}])
    p = run_baselines(det, samples, [Baseline.CV])
    tokens, dt, _ = offsets(samples)
    want = dt[tokens.index(f"B-{frame}")]
    np.testing.assert_allclose(p.column("x_m").to_numpy() - x, vx * want, atol=1e-9)
    np.testing.assert_allclose(p.column("y_m").to_numpy(), vy * want, atol=1e-9)


def test_write_baselines_workspace(tmp_path):
    ws = tmp_path / "W"
    (ws / "samples").mkdir(parents=True)
    samples = make_samples({"A": SCENES["A"]}, split="val")
    train = make_samples({"B": SCENES["B"]}, split="train")
    pq.write_table(samples, ws / "samples" / "A.parquet")
    pq.write_table(train, ws / "samples" / "B.parquet")
    (ws / "detections").mkdir()
    pq.write_table(make_dets([{"sample_token": "A-0"}, {"sample_token": "B-0"}]),
                   ws / "detections" / "det.parquet")
    out, _preds = write_baselines(ws, "det", [Baseline.CV], split="val")
    assert out == ws / "predictions" / "det-baselines.parquet"
    assert set(pq.read_table(out).column("sample_token").to_pylist()) == {"A-0"}
    cfg = json.loads(out.with_suffix(".json").read_text())
    assert cfg["methods"] == ["cv"] and cfg["split"] == "val"
    assert cfg["config"]["fallback_dt_s"] == 0.5
    with pytest.raises(FdInputError, match="split 'test'"):
        write_baselines(ws, "det", [Baseline.CV], split="test")
    with pytest.raises(FdInputError, match="not found"):
        write_baselines(ws, "nope", [Baseline.CV])


def test_table1_finding_real_scene(real_workspace, tmp_path):
    """simdet → cp-static / cv → evaluate → breakdown on the real scene (a parking lot: its cars
    are static but for one, so the finding is asserted on pedestrians, which do move):
    cp-static wins ADE/FDE yet scores 0 AP_f on moving objects and a lower mAP_f than cv."""
    import csv

    from pipeline.evaluate import evaluate_workspace
    from pipeline.simdet import write_simdet
    from reports.render import ReportFormat, ReportTable, report_table

    w = tmp_path / "real"
    shutil.copytree(real_workspace, w)  # the shared workspace stays as prepared
    write_simdet(w)
    preds, _ = write_baselines(w, "simdet", [Baseline.CP_STATIC, Baseline.CV])
    evaluate_workspace(w, preds, split="mini_val", out=w / "eval")

    def table(cls):
        text = report_table(ReportTable.BREAKDOWN, workspace=w, fmt=ReportFormat.CSV, cls=cls)
        return {r["Method"]: r for r in csv.DictReader(text.splitlines())}

    ped = table("pedestrian")
    st, cv = ped["simdet+cp-static"], ped["simdet+cv"]
    assert float(st["ADE avg"]) < float(cv["ADE avg"])
    assert float(st["FDE avg"]) < float(cv["FDE avg"])
    assert float(st["AP_f linear"]) == 0.0 and float(st["AP_f non-linear"]) == 0.0
    assert float(cv["AP_f linear"]) > 10 and float(cv["AP_f non-linear"]) > 5
    assert float(st["mAP_f"]) < float(cv["mAP_f"])
    car = table("car")
    assert float(car["simdet+cp-static"]["ADE@60"]) < float(car["simdet+cv"]["ADE@60"])
    assert float(car["simdet+cp-static"]["FDE@60"]) < float(car["simdet+cv"]["FDE@60"])
