"""The `methods` / `method_settings` tables: the flattening, the training record, one row per
method from every writer command, and the join to `metrics` in `fd query`."""

from __future__ import annotations

import io
import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from toyworld import make_toy_workspace

from fd.cli import main
from futuredet.config import Method, apply_overrides, make_config
from futuredet.train import train
from pipeline.errors import FdInputError
from pipeline.io import write_bytes_atomic, write_parquet_atomic
from pipeline.methods import (
    METHOD_SETTINGS,
    METHODS,
    record_methods,
    settings_rows,
    training_record,
)
from pipeline.schemas import TRAIN_LOG
from reports.query import query_workspace
from trajectron.config import make_config as trajectron_config
from trajectron.train import train as train_trajectron

TOY = {"frames": 4, "nsweeps": 2, "cars": 3, "pedestrians": 1, "extent_m": 8,
       "car_speed_max_mps": 2.0}
SMALL = ["x_min_m=-12.8", "x_max_m=12.8", "y_min_m=-12.8", "y_max_m=12.8", "pillar_m=0.8",
         "pfn_channels=16", "layer_nums=1,1", "layer_strides=1,2", "layer_channels=16,32",
         "up_channels=32,32", "out_stride=1", "head_channels=32", "head_conv_channels=16",
         "num_workers=0", "val_split=train", "validate=false", "batch_size=1", "epochs=1"]


def run(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    return exc.value.code, capsys.readouterr().err


def row(ws, method: str) -> dict:
    t = pq.read_table(ws / "methods" / f"{method}.parquet")
    assert t.schema.equals(METHODS) and t.num_rows == 1
    return t.to_pylist()[0]


def settings(ws, method: str) -> dict:
    t = pq.read_table(ws / "method_settings" / f"{method}.parquet")
    assert t.schema.equals(METHOD_SETTINGS)
    assert set(t.column("method").to_pylist()) == {method}
    return dict(zip(t.column("key").to_pylist(), t.column("value").to_pylist()))


def test_settings_rows_flatten_to_set_text():
    record = {"config_version": 1, "method": "futuredet", "x": None,
              "decode": {"rank": "last", "gate_car_m": 2.0, "max_per_class": 100},
              "model": {"layer_nums": [1, 2, 2], "recurrent": True}}
    assert settings_rows(record) == [
        ("decode.gate_car_m", "2.0"), ("decode.max_per_class", "100"), ("decode.rank", "last"),
        ("method", "futuredet"), ("model.layer_nums", "1,2,2"), ("model.recurrent", "true"),
        ("x", None)]


def test_training_record_sums_the_processes_wall_time(tmp_path):
    """Steps from the checkpoint; wall_s restarts in a resumed process: 3 + 1.5 s."""
    buf = io.BytesIO()
    torch.save({"model": {}, "position": {"epoch": 1, "step_in_epoch": 0, "global_step": 7}},
               buf)
    write_bytes_atomic(buf.getvalue(), tmp_path / "checkpoints" / "last.pt")
    log = [{"epoch": 0, "step": s, "split": "train", "metric": "loss", "value": 1.0,
            "wall_s": w, "note": None} for s, w in [(1, 1.0), (2, 2.0), (3, 3.0), (4, 0.5),
                                                      (7, 1.5)]]
    write_parquet_atomic(pa.Table.from_pylist(log, schema=TRAIN_LOG),
                         tmp_path / "train_log.parquet")
    assert training_record(tmp_path) == (7, 4.5)
    assert training_record(tmp_path / "nope") == (None, None)


def test_record_methods_checks_before_writing(tmp_path):
    for kwargs in ({"methods": ["ok", "../x"], "kind": "predictions"},
                   {"methods": ["ok"], "kind": "boxes"}):
        with pytest.raises(FdInputError):
            record_methods(tmp_path, kwargs["methods"], producer="test", kind=kwargs["kind"],
                           output=tmp_path / "p.parquet", config={})
    with pytest.raises(FdInputError, match="JSON object"):
        record_methods(tmp_path, ["ok"], producer="test", kind="detections",
                       output=tmp_path / "p.parquet", config=[1])
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_toy_workspace(tmp_path_factory.mktemp("methods") / "toy", **TOY)


def test_every_writer_command_records_its_methods(ws, tmp_path, capsys):
    code, err = run(["detect", "--simulated", "--data", ws, "--seed", "3"], capsys)
    assert code == 0, err
    r = row(ws, "simdet")
    assert (r["producer"], r["kind"], r["output"], r["source"], r["run"], r["train_steps"]) == \
        ("detect --simulated", "detections", str(ws / "detections" / "simdet.parquet"), None,
         None, None)
    assert json.loads(r["config_json"])["seed"] == 3 and settings(ws, "simdet")["seed"] == "3"
    assert r["simulated"] is True and r["source_method"] is None

    code, err = run(["run-baselines", "--data", ws, "--detections", "simdet", "--methods",
                     "cp,cv"], capsys)
    assert code == 0, err
    for m in ("simdet+cp", "simdet+cv"):
        r = row(ws, m)
        assert (r["producer"], r["kind"], r["source"]) == (
            "run-baselines", "predictions", str(ws / "detections" / "simdet.parquet"))
        assert settings(ws, m)["baselines"] == "cp,cv" and settings(ws, m)["fallback_dt_s"] == "0.5"
        assert (r["source_method"], r["simulated"]) == ("simdet", True)

    code, err = run(["track", "--data", ws, "--detections", "simdet"], capsys)
    assert code == 0, err
    r = row(ws, "simdet-track")
    assert (r["producer"], r["kind"]) == ("track", "tracks")
    assert settings(ws, "simdet-track")["tracker.max_age"] == "3"
    assert (r["source_method"], r["simulated"]) == ("simdet", True)
    # one step further down the lineage: forecasts of the simulated detections' tracks
    code, err = run(["run-baselines", "--data", ws, "--tracks", "simdet-track", "--methods",
                     "cv"], capsys)
    assert code == 0, err
    r = row(ws, "simdet-track+cv")
    assert (r["source_method"], r["simulated"], r["source"]) == \
        ("simdet-track", True, str(ws / "tracks" / "simdet-track.parquet"))

    sub = tmp_path / "sub.json"
    code, err = run(["export", "--data", ws, "--predictions", ws / "detections" / "simdet.parquet",
                     "--split", "train", "--out", sub], capsys)
    assert code == 0, err
    code, err = run(["import", sub, "--format", "nuscenes-json", "--method", "imp", "--data", ws],
                    capsys)
    assert code == 0, err
    r = row(ws, "imp")
    assert (r["producer"], r["kind"], r["source"]) == ("import", "detections", str(sub))
    assert settings(ws, "imp")["format"] == "nuscenes-json"
    assert r["simulated"] is False
    rec = json.loads((ws / "detections" / "imp.json").read_text())  # the README's <stem>.json
    assert (rec["command"], rec["config"]["file"], rec["config"]["method"]) == \
        ("import", str(sub), "imp")

    run_dir = tmp_path / "det"
    train(apply_overrides(make_config(Method.DETECTOR), SMALL), ws, run_dir, max_steps=1,
          progress=False)
    code, err = run(["infer", "--run", run_dir, "--data", ws, "--split", "train", "--set",
                     "decode.score_threshold=0.2"], capsys)
    assert code == 0, err
    r = row(ws, "det")
    assert (r["producer"], r["kind"], r["run"], r["train_steps"]) == \
        ("infer", "detections", str(run_dir), 1)
    assert r["train_wall_s"] is not None and r["train_wall_s"] >= 0
    s = settings(ws, "det")
    assert (s["decode.score_threshold"], s["method"], s["grid.pillar_m"]) == ("0.2", "detector",
                                                                              "0.8")
    assert (r["source_method"], r["simulated"]) == (None, False)
    beside = json.loads((ws / "detections" / "det.json").read_text())  # fd infer's <stem>.json
    assert (beside["command"], beside["method"], beside["run"], beside["split"]) == \
        ("infer", "det", str(run_dir), "train")
    assert beside["config"]["decode"]["score_threshold"] == 0.2
    assert beside["config"] == json.loads(r["config_json"])

    tpp = tmp_path / "tpp"
    train_trajectron(trajectron_config(["train.epochs=1", "train.batch_size=8"]), ws, tpp,
                     max_steps=1, progress=False)
    code, err = run(["infer", "--run", tpp, "--data", ws, "--tracks", "simdet-track", "--split",
                     "train", "--k", "2"], capsys)
    assert code == 0, err
    r = row(ws, "simdet-track+trajectron")
    assert (r["producer"], r["kind"], r["run"], r["source"], r["train_steps"]) == \
        ("infer --tracks", "predictions", str(tpp), str(ws / "tracks" / "simdet-track.parquet"), 1)
    assert settings(ws, "simdet-track+trajectron")["infer.k"] == "2"
    assert (r["source_method"], r["simulated"]) == ("simdet-track", True)

    code, err = run(["detect", "--simulated", "--data", ws, "--seed", "4"], capsys)
    assert code == 0 and settings(ws, "simdet")["seed"] == "4"  # a rerun replaces the row


def test_query_joins_metrics_to_method_settings(ws, capsys):
    code, err = run(["detect", "--simulated", "--data", ws, "--method", "sd"], capsys)
    assert code == 0, err
    code, err = run(["run-baselines", "--data", ws, "--detections", "sd", "--methods", "cv",
                     "--fallback-dt-s", "0.25"], capsys)
    assert code == 0, err
    code, err = run(["evaluate", "--data", ws, "--predictions",
                     ws / "predictions" / "sd-baselines.parquet", "--split", "train", "--out",
                     ws / "eval"], capsys)
    assert code == 0, err
    out = query_workspace(ws, "SELECT s.value AS dt, m.method, count(*) AS n FROM metrics m "
                              "JOIN method_settings s USING (method) WHERE s.key = "
                              "'fallback_dt_s' GROUP BY ALL", "csv").strip().splitlines()
    assert out[0] == "dt,method,n" and len(out) == 2 and out[1].startswith("0.25,sd+cv,")


def test_python_api_records_the_same_rows_as_the_cli(ws, tmp_path, capsys):
    """The stage functions record their own rows: write_simdet / write_baselines / write_tracks
    called directly give the CLI's rows (all but the output path), so the README's
    metrics ⋈ method_settings query keeps them."""
    import shutil

    from baselines.constant import Baseline, write_baselines
    from baselines.tracking import write_tracks
    from pipeline.formats import Format, import_submission, write_nuscenes_json
    from pipeline.simdet import SimDetConfig, write_simdet

    api = tmp_path / "api"
    shutil.copytree(ws, api, ignore=shutil.ignore_patterns("methods", "method_settings",
                                                           "detections", "predictions",
                                                           "tracks", "eval"))
    cli = tmp_path / "cli"
    shutil.copytree(api, cli)
    write_simdet(api, config=SimDetConfig(method="py", seed=5))
    write_baselines(api, "py", [Baseline.CV], split="train")
    write_tracks(api, "py")
    sub = tmp_path / "sub.json"
    samples = pq.read_table(api / "samples").column("sample_token").to_pylist()
    write_nuscenes_json(pq.read_table(api / "detections" / "py.parquet"), samples, sub)
    import_submission(sub, Format.NUSCENES_JSON, "imp", api)
    for argv in (["detect", "--simulated", "--method", "py", "--seed", "5"],
                 ["run-baselines", "--detections", "py", "--methods", "cv", "--split", "train"],
                 ["track", "--detections", "py"],
                 ["import", sub, "--format", "nuscenes-json", "--method", "imp"]):
        code, err = run([*argv, "--data", cli], capsys)
        assert code == 0, err
    assert (json.loads((api / "detections" / "imp.json").read_text())["config"]
            == json.loads((cli / "detections" / "imp.json").read_text())["config"])
    for m in ("py", "py+cv", "py-track", "imp"):
        a, c = row(api, m), row(cli, m)
        for r, w in ((a, api), (c, cli)):
            r["output"], r["source"] = (None if v is None else v.replace(str(w), "W")
                                        for v in (r["output"], r["source"]))
            r.pop("fd_version")
        assert a == c, m
        assert settings(api, m) == settings(cli, m)
    assert row(api, "py+cv")["simulated"] and row(api, "py-track")["source_method"] == "py"


def test_simulated_mark_follows_the_lineage(ws, tmp_path, capsys):
    """† on simdet-track+cv (two steps below the simulated detector) in the tables and in
    what the plots read, from the methods rows' `simulated` column; a learned-looking name
    from the same lineage is marked too, an import is not."""
    from reports.render import ReportFormat, ReportTable, report_table, simulated_detectors

    for argv in (["detect", "--simulated", "--method", "noisy"],
                 ["track", "--detections", "noisy", "--method", "looks-learned"],
                 ["run-baselines", "--tracks", "looks-learned", "--methods", "cv"]):
        code, err = run([*argv, "--data", ws], capsys)
        assert code == 0, err
    sims = simulated_detectors(ws)
    assert {"noisy", "looks-learned", "looks-learned+cv"} <= set(sims)
    assert "imp" not in sims
    # an evaluation folder inside W: the tables and plots read W's methods rows beside it
    code, err = run(["evaluate", "--data", ws, "--predictions",
                     ws / "predictions" / "looks-learned-baselines.parquet", "--split", "train",
                     "--out", ws / "eval-lineage"], capsys)
    assert code == 0, err
    text = report_table(ReportTable.RESULTS, eval_dir=ws / "eval-lineage",
                        fmt=ReportFormat.MARKDOWN, k=1, cls="car")
    assert "looks-learned+cv†" in text
    out = query_workspace(ws, "SELECT method, simulated FROM methods WHERE method LIKE "
                              "'looks-learned%' ORDER BY 1", "csv").strip().splitlines()
    assert out == ["method,simulated", "looks-learned,True", "looks-learned+cv,True"]
