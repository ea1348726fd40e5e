"""`fd track`, `fd run-baselines --tracks` and `fd infer --tracks` through the command line:
outputs, and bad input as one `fd: error:` line, exit 2, nothing written."""

from __future__ import annotations

import json
import shutil

import pyarrow.compute as pc
import pytest
import tiny

from pipeline.io import read_table, write_parquet_atomic
from pipeline.schemas import listed_sample_tokens
from pipeline.simdet import write_simdet


def run(argv, capsys) -> tuple[int, str]:
    return tiny.code_and_err(capsys, *argv)


files = tiny.files
@pytest.fixture()
def ws(real_workspace, tmp_path):
    w = shutil.copytree(real_workspace, tmp_path / "real")
    write_simdet(w)
    return w


def test_track_then_baselines_from_tracks(ws, capsys):
    code, err = run(["track", "--data", ws, "--detections", "simdet"], capsys)
    assert code == 0, err
    tracks = read_table(ws / "tracks" / "simdet-track.parquet")
    det = read_table(ws / "detections" / "simdet.parquet")
    assert tracks.num_rows == det.num_rows and tracks.column("track_id").null_count == 0
    assert set(listed_sample_tokens(tracks)) == set(read_table(ws / "samples").column(
        "sample_token").to_pylist())  # simdet covers every sample; tracks carry it
    record = json.loads((ws / "tracks" / "simdet-track.json").read_text())
    assert record["config"]["max_age"] == 3 and record["oracle"] is False
    assert record["rule"] == record["config"]["rule"] == "centerpoint"
    assert record["config"]["gate_m"] == {"car": 4.0, "pedestrian": 1.0}
    code, err = run(["track", "--data", ws, "--detections", "simdet", "--rule", "fd"], capsys)
    assert code == 0 and "rule fd" in err, err
    fd_rule = json.loads((ws / "tracks" / "simdet-track-fd.json").read_text())
    assert fd_rule["rule"] == "fd" and read_table(
        ws / "tracks" / "simdet-track-fd.parquet").num_rows == det.num_rows
    code, err = run(["run-baselines", "--data", ws, "--tracks", "simdet-track", "--methods",
                     "cv,cv-multi"], capsys)
    assert code == 0, err
    preds = read_table(ws / "predictions" / "simdet-track-baselines.parquet")
    assert set(preds.column("method").unique().to_pylist()) == {"simdet-track+cv",
                                                                "simdet-track+cv-multi"}
    multi = preds.filter(pc.equal(preds.column("method"), "simdet-track+cv-multi"))
    assert multi.num_rows == 5 * det.num_rows * 7
    code, err = run(["track", "--data", ws, "--detections", "simdet", "--oracle"], capsys)
    assert code == 0, err
    assert (ws / "tracks" / "simdet-oracle.parquet").is_file()


@pytest.mark.parametrize("case", ["unknown-detections", "no-velocity", "bad-method",
                                  "both-inputs", "unknown-tracks", "tracks-to-futuredet-run",
                                  "max-age-0", "unknown-rule"])
def test_bad_input_one_line_nothing_written(case, ws, capsys, tmp_path):
    if case == "no-velocity":
        det = read_table(ws / "detections" / "simdet.parquet")
        det = det.set_column(det.schema.get_field_index("vx_mps"), "vx_mps",
                             pc.if_else(pc.equal(det.column("detection_id"), 0), None,
                                        det.column("vx_mps")))
        write_parquet_atomic(det, ws / "detections" / "novel.parquet")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"method": "futuredet"}))
    argv = {
        "unknown-detections": ["track", "--data", ws, "--detections", "nope"],
        "no-velocity": ["track", "--data", ws, "--detections", "novel"],
        "bad-method": ["track", "--data", ws, "--detections", "simdet", "--method", "../x"],
        "both-inputs": ["run-baselines", "--data", ws, "--detections", "simdet", "--tracks",
                        "simdet"],
        "unknown-tracks": ["run-baselines", "--data", ws, "--tracks", "nope"],
        "tracks-to-futuredet-run": ["infer", "--run", run_dir, "--data", ws, "--tracks", "x"],
        "max-age-0": ["track", "--data", ws, "--detections", "simdet", "--max-age", "0"],
        "unknown-rule": ["track", "--data", ws, "--detections", "simdet", "--rule", "sort"],
    }[case]
    before = files(ws)
    code, err = run(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fd: error: "), err
    assert "Traceback" not in err
    assert files(ws) == before
