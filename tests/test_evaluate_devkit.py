"""Parity with nuscenes-devkit DetectionEval (detection_cvpr_2019) on the real scene.

With --horizon-steps 0, fd's AP_det per threshold for cars must equal the devkit's AP on the
same boxes to 1e-6. Predictions are derived from the scene's ground truth: perturbed, some
dropped, false positives added (also far ones, outside the 50 m range).
"""

from __future__ import annotations

import json

import numpy as np
import pytest


def _results(nusc, seed: int) -> dict:
    """A submission derived from the ground truth of every sample."""
    rng = np.random.default_rng(seed)
    results = {}
    for sample in nusc.sample:
        boxes = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            if ann["category_name"] not in ("vehicle.car", "human.pedestrian.adult"):
                continue
            if rng.random() < 0.15:  # dropped
                continue
            t = np.array(ann["translation"]) + np.r_[rng.normal(0, 0.35, 2), 0.0]
            name = "car" if ann["category_name"] == "vehicle.car" else "pedestrian"
            boxes.append({"translation": t.tolist(), "size": ann["size"],
                              "rotation": ann["rotation"], "velocity": [0.0, 0.0],
                              "detection_name": name, "detection_score": float(rng.random()),
                              "attribute_name": ""})
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
                        ["ego_pose_token"])
        for _ in range(int(rng.integers(3, 12))):  # false positives, some beyond 50 m
            t = np.array(pose["translation"]) + np.r_[rng.uniform(-60, 60, 2), 0.0]
            boxes.append({"translation": t.tolist(), "size": [1.9, 4.5, 1.6],
                              "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0],
                              "detection_name": "car", "detection_score": float(rng.random()),
                              "attribute_name": ""})
        results[sample["token"]] = [dict(b, sample_token=sample["token"]) for b in boxes]
    return {"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                     "use_map": False, "use_external": False}, "results": results}


@pytest.mark.parametrize("seed", [0, 1])
def test_ap_det_equals_devkit(real_nusc, real_workspace, tmp_path, seed):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    from pipeline.evaluate import evaluate_workspace
    from pipeline.formats import read_nuscenes_json

    doc = _results(real_nusc, seed)
    path = tmp_path / f"results_{seed}.json"
    path.write_text(json.dumps(doc))
    ev = DetectionEval(real_nusc, config_factory("detection_cvpr_2019"), str(path), "mini_val",
                       output_dir=str(tmp_path / "devkit"), verbose=False)
    metrics, _ = ev.evaluate()

    table, _ = read_nuscenes_json(path, "derived")
    res = evaluate_workspace(real_workspace, table, split="mini_val", classes=("car",),
                             ks=(1,), horizon_steps=0)
    for th in (0.5, 1.0, 2.0, 4.0):
        devkit = metrics.get_label_ap("car", th)
        assert 0.01 < devkit < 0.99  # a non-trivial case
        assert res.value("AP_det", threshold_m=th) == pytest.approx(devkit, abs=1e-6), th
    mean = np.mean([metrics.get_label_ap("car", th) for th in (0.5, 1.0, 2.0, 4.0)])
    assert res.value("AP_det") == pytest.approx(mean, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_ap_det_equals_devkit_with_a_bus_only_sample(real_nusc, real_workspace, tmp_path, seed):
    """A submission sample whose only box is a `bus` (a class fd does not evaluate) is still
    covered: `fd import` records it, `fd evaluate` keeps its ground truth, and AP_det equals
    the devkit's on the same file (the sample's cars are all false negatives)."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from typer.testing import CliRunner

    from fd.cli import app
    from pipeline.evaluate import evaluate_workspace
    from pipeline.io import read_table
    from pipeline.schemas import listed_sample_tokens

    doc = _results(real_nusc, seed)
    # the sample with the most car annotations gets a single bus box instead of its boxes
    cars = {s["token"]: sum(real_nusc.get("sample_annotation", a)["category_name"] == "vehicle.car"
                            for a in s["anns"]) for s in real_nusc.sample}
    bus_only = max(cars, key=cars.get)
    assert cars[bus_only] > 0
    car = next(b for b in doc["results"][bus_only] if b["detection_name"] == "car")
    doc["results"][bus_only] = [dict(car, detection_name="bus", size=[2.9, 11.0, 3.5])]
    path = tmp_path / "results.json"
    path.write_text(json.dumps(doc))
    ev = DetectionEval(real_nusc, config_factory("detection_cvpr_2019"), str(path), "mini_val",
                       output_dir=str(tmp_path / "devkit"), verbose=False)
    metrics, _ = ev.evaluate()

    out = tmp_path / "bus.parquet"
    r = CliRunner().invoke(app, ["import", "--data", str(real_workspace), "--format",
                                 "nuscenes-json", "--method", "bus", str(path),
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    table = read_table(out, "detections")
    assert bus_only not in set(table.column("sample_token").to_pylist())
    assert bus_only in listed_sample_tokens(table)
    assert len(listed_sample_tokens(table)) == len(real_nusc.sample)
    res = evaluate_workspace(real_workspace, out, split="mini_val", classes=("car",), ks=(1,),
                             horizon_steps=0)
    assert res.summary["samples_evaluated"] == len(real_nusc.sample)
    for th in (0.5, 1.0, 2.0, 4.0):
        devkit = metrics.get_label_ap("car", th)
        assert 0.01 < devkit < 0.99
        assert res.value("AP_det", threshold_m=th) == pytest.approx(devkit, abs=1e-6), th


def test_forecasting_on_the_real_scene_identity(real_workspace):
    """Ground-truth trajectories as predictions → AP_f 1 for the counted GT, ADE = FDE = 0."""
    import pyarrow as pa

    from pipeline.evaluate import evaluate_workspace
    from pipeline.schemas import PREDICTIONS
    from pipeline.workspace import Workspace

    ws = Workspace(real_workspace)
    tracks, boxes = ws.read("gt_tracks"), ws.read("gt_boxes")
    full = {(r["sample_token"], r["instance_token"]): r["class"]
            for r in tracks.to_pylist()
            if r["complete"] and r["num_lidar_pts"] + r["num_radar_pts"] > 0}
    ids = {key: i for i, key in enumerate(sorted(full))}
    rows = []
    for b in boxes.to_pylist():
        key = (b["sample_token"], b["instance_token"])
        if key not in full:
            continue
        rows.append(dict(method="gt", sample_token=b["sample_token"], detection_id=ids[key],
                         hypothesis=0, step=b["step"], **{"class": full[key]},
                         x_m=b["x_m"], y_m=b["y_m"], z_m=b["z_m"], w_m=b["w_m"], l_m=b["l_m"],
                         h_m=b["h_m"], yaw_rad=b["yaw_rad"], vx_mps=b["vx_mps"],
                         vy_mps=b["vy_mps"], detection_score=0.5 + 0.4 * np.sin(ids[key]),
                         forecast_score=0.5))
    table = pa.Table.from_pylist(rows, schema=PREDICTIONS)
    res = evaluate_workspace(real_workspace, table, split="mini_val", ks=(1,), allow_subset=True)
    for cls in ("car", "pedestrian"):
        assert res.value("AP_f", cls=cls) == pytest.approx(1.0, abs=1e-12)
        assert res.value("ADE", cls=cls) == 0.0
    m = res.matches.to_pylist()
    assert all(r["pred_subclass"] == r["gt_subclass"] for r in m if r["tp_det"])
