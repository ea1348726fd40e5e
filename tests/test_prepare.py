"""`fd prepare` on the real scene: golden counts, hand-checked trajectories, resume, bad input.

Golden values (history; change only with a reason):
  1. 2026-12-13 initial. scene-0916 (mini_val): 41 samples; with --nsweeps 10
     --allow-missing-sweeps 42 sweep records (41 keyframes + the previous keyframe, which is
     the 9th LIDAR_TOP record back from frame 2 and the only non-key record whose file exists)
     and 359 missing; cars 1598 annotations, 1260 with a complete 3 s future: 1258 static,
     1 linear, 1 non-linear (a parking lot); pedestrians 427, 289 complete: 186 / 73 / 30.
     Cross-checked by `_naive_subclasses`, an independent per-annotation loop over the devkit.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from unittest import mock

import duckdb
import numpy as np
import pyarrow.parquet as pq
import pytest
from pyquaternion import Quaternion
from shapely.geometry import Polygon

from pipeline.errors import FdInputError
from pipeline.prepare import prepare_workspace
from pipeline.workspace import Workspace
from tests.conftest import REAL_VERSION


def _q(ws, sql):
    con = duckdb.connect()
    for t in ("samples", "sweeps", "gt_tracks", "gt_boxes"):
        con.sql(f"CREATE VIEW {t} AS SELECT * FROM read_parquet('{ws}/{t}/*.parquet')")
    return con.sql(sql).fetchall()


def test_golden_counts(real_workspace):
    assert _q(real_workspace, "select count(*) from samples") == [(41,)]
    assert _q(real_workspace, "select count(*), max(sweep_idx) from sweeps") == [(41, 0)]
    rows = _q(real_workspace, """select class, count(*), sum(complete::int),
        count(*) filter (subclass='static'), count(*) filter (subclass='linear'),
        count(*) filter (subclass='nonlinear') from gt_tracks group by 1 order by 1""")
    assert rows == [("car", 1598, 1260, 1258, 1, 1), ("pedestrian", 427, 289, 186, 73, 30)]
    assert _q(real_workspace, "select count(*) from gt_tracks where complete <> (subclass is not null)") == [(0,)]
    assert _q(real_workspace, "select distinct split from samples") == [("mini_val",)]


def test_sweeps_with_allow_missing(real_root, tmp_path):
    with pytest.raises(FdInputError, match=r"359 sweep file\(s\) missing, first: .*sweeps/LIDAR_TOP/"):
        prepare_workspace(real_root, REAL_VERSION, tmp_path / "a", progress=False)
    assert not (tmp_path / "a").exists()
    res = prepare_workspace(real_root, REAL_VERSION, tmp_path / "b", allow_missing_sweeps=True, progress=False)
    assert res.counts["sweeps"] == 42 and res.missing_sweeps == 359
    assert _q(tmp_path / "b", "select sum(num_sweeps), sum(num_missing_sweeps) from samples") == [(42, 359)]
    # the one non-key sweep record is the previous keyframe: its transform maps its points
    # into the keyframe frame consistently with the global poses
    s = Workspace(tmp_path / "b").read("samples").to_pandas().set_index("lidar_token")
    sw = Workspace(tmp_path / "b").read("sweeps").to_pandas()
    row = sw[sw.sweep_idx > 0].iloc[0]
    key = s[s.sample_token == row.sample_token].iloc[0]
    prev = s.loc[row.sample_data_token]
    expect = np.linalg.inv(np.reshape(key.lidar_to_global, (4, 4))) @ np.reshape(prev.lidar_to_global, (4, 4))
    np.testing.assert_allclose(np.reshape(row.sweep_to_keyframe, (4, 4)), expect, atol=1e-9)
    assert row.dt_s == pytest.approx((key.timestamp_us - prev.timestamp_us) * 1e-6)


def test_trajectories_follow_next_annotations(real_workspace, real_nusc):
    boxes = Workspace(real_workspace).read("gt_boxes").to_pandas()
    tracks = Workspace(real_workspace).read("gt_tracks").to_pandas()
    picks = tracks[tracks.complete].sort_values("annotation_token").iloc[[0, 100, 700, 1500]]
    for _, tr in picks.iterrows():
        ann = real_nusc.get("sample_annotation", tr.annotation_token)
        traj = boxes[(boxes.sample_token == tr.sample_token) &
                     (boxes.instance_token == tr.instance_token)].sort_values("step")
        assert list(traj.step) == list(range(7))
        for k, b in enumerate(traj.itertuples()):
            assert b.annotation_token == ann["token"]
            assert (b.x_m, b.y_m, b.z_m) == tuple(ann["translation"])
            assert (b.w_m, b.l_m, b.h_m) == tuple(ann["size"])
            assert b.yaw_rad == pytest.approx(Quaternion(ann["rotation"]).yaw_pitch_roll[0], abs=1e-12)
            v = real_nusc.box_velocity(ann["token"])
            assert (b.vx_mps, b.vy_mps) == pytest.approx((v[0], v[1]), abs=1e-9)
            if k < 6:
                ann = real_nusc.get("sample_annotation", ann["next"])


def _naive_subclasses(nusc, cls_prefixes):
    """Independent per-annotation loop over the devkit: subclass counts of complete futures."""
    counts = {"static": 0, "linear": 0, "nonlinear": 0}

    def poly(xy, wl, yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        pts = [(xy[0] + dl * c - dw * s, xy[1] + dl * s + dw * c)
               for dl, dw in ((wl[1] / 2, wl[0] / 2), (-wl[1] / 2, wl[0] / 2),
                              (-wl[1] / 2, -wl[0] / 2), (wl[1] / 2, -wl[0] / 2))]
        return Polygon(pts)

    for ann in nusc.sample_annotation:
        if not ann["category_name"].startswith(cls_prefixes):
            continue
        chain = [ann]
        while len(chain) < 7 and chain[-1]["next"]:
            chain.append(nusc.get("sample_annotation", chain[-1]["next"]))
        if len(chain) < 7:
            continue
        a0, a6 = chain[0], chain[-1]
        y0, y6 = Quaternion(a0["rotation"]).yaw_pitch_roll[0], Quaternion(a6["rotation"]).yaw_pitch_roll[0]
        p0, p6 = poly(a0["translation"], a0["size"], y0), poly(a6["translation"], a6["size"], y6)
        dt = (nusc.get("sample", a6["sample_token"])["timestamp"] -
              nusc.get("sample", a0["sample_token"])["timestamp"]) * 1e-6
        v = np.nan_to_num(nusc.box_velocity(a0["token"]))
        shifted = poly(np.array(a0["translation"][:2]) + v[:2] * dt, a0["size"], y0)
        if p0.intersection(p6).area > 0:
            counts["static"] += 1
        elif shifted.intersection(p6).area > 0:
            counts["linear"] += 1
        else:
            counts["nonlinear"] += 1
    return counts


def test_subclass_counts_match_naive_devkit_loop(real_workspace, real_nusc):
    got = dict(_q(real_workspace, "select subclass, count(*) from gt_tracks where class='car' and complete group by 1"))
    assert got == _naive_subclasses(real_nusc, ("vehicle.car",))
    got = dict(_q(real_workspace, "select subclass, count(*) from gt_tracks where class='pedestrian' and complete group by 1"))
    assert got == _naive_subclasses(real_nusc, ("human.pedestrian.",))


def test_resume_after_interruption_gives_identical_tables(real_root, tmp_path):
    full = prepare_workspace(real_root, REAL_VERSION, tmp_path / "full", nsweeps=1, progress=False)
    out = tmp_path / "resumed"
    prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    # simulate a crash mid-scene: two of the scene's files gone, progress marker present
    (out / "samples" / "scene-0916.parquet").unlink()
    (out / "gt_boxes" / "scene-0916.parquet").unlink()
    (out / "prepare.json").rename(out / ".prepare-progress.json")
    res = prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    assert res.scenes_skipped == 0
    for t in ("samples", "sweeps", "gt_tracks", "gt_boxes"):
        a = pq.read_table(full.out / t / "scene-0916.parquet")
        b = pq.read_table(out / t / "scene-0916.parquet")
        assert a.equals(b), t
    again = prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    assert again.scenes_skipped == 1
    cfg = json.loads((out / "prepare.json").read_text())
    assert cfg["config"]["nsweeps"] == 1 and cfg["scenes"] == ["scene-0916"]
    assert not (out / ".prepare-progress.json").exists()


def test_truncated_finished_scene_is_rebuilt(real_root, tmp_path):
    out = tmp_path / "ws"
    prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    want = {t: (out / t / "scene-0916.parquet").read_bytes()
            for t in ("samples", "sweeps", "gt_tracks", "gt_boxes")}
    damaged = out / "gt_tracks" / "scene-0916.parquet"
    damaged.write_bytes(want["gt_tracks"][: len(want["gt_tracks"]) // 2])  # footer gone
    res = prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    assert res.scenes_skipped == 0  # the finished-looking scene was rebuilt
    for t, data in want.items():
        assert (out / t / "scene-0916.parquet").read_bytes() == data, t


def test_other_settings_refused_without_overwrite(real_root, tmp_path):
    prepare_workspace(real_root, REAL_VERSION, tmp_path, nsweeps=1, progress=False)
    with pytest.raises(FdInputError, match="other settings"):
        prepare_workspace(real_root, REAL_VERSION, tmp_path, nsweeps=1, classes=["car"], progress=False)
    res = prepare_workspace(real_root, REAL_VERSION, tmp_path, nsweeps=1, classes=["car"], overwrite=True,
                  progress=False)
    assert res.counts["gt_tracks"] == 1598


@pytest.mark.parametrize("kwargs, message", [
    (dict(dataroot="/nonexistent/root"), "dataroot not found"),
    (dict(version="v9.9"), "unknown version 'v9.9'"),
    (dict(split="val"), "unknown split 'val' for v1.0-mini; known: mini_train, mini_val"),
    (dict(scenes=["scene-9999"]), "unknown scene"),
    (dict(classes=["truck"]), "unknown class"),
    (dict(nsweeps=0), "--nsweeps must be"),
    (dict(out="FILE/ws"), "not writable"),
])
def test_bad_input_writes_nothing(real_root, tmp_path, kwargs, message):
    args = dict(dataroot=real_root, version=REAL_VERSION, out=tmp_path / "ws", nsweeps=1)
    args.update(kwargs)
    if args["out"] == "FILE/ws":
        (tmp_path / "file").write_text("x")
        args["out"] = tmp_path / "file" / "ws"
    with pytest.raises(FdInputError, match=message):
        prepare_workspace(progress=False, **args)
    assert not (tmp_path / "ws").exists()


def test_unwritable_output(real_root, tmp_path):
    """An output folder this process cannot write: chmod 0o500 where that binds (not root);
    as root (who writes any mode) a read-only tmpfs mounted there."""
    ro = tmp_path / "ro"
    ro.mkdir()
    root = os.geteuid() == 0
    if root:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,ro", "tmpfs", str(ro)],
                           capture_output=True, text=True, check=False)
        if r.returncode != 0:
            pytest.skip(f"root cannot mount a read-only tmpfs here, so no folder is read-only "
                        f"to it: {r.stderr.strip() or r.returncode}")
    else:
        ro.chmod(0o500)
    try:
        assert not os.access(ro, os.W_OK)
        with pytest.raises(FdInputError, match="not writable"):
            prepare_workspace(real_root, REAL_VERSION, ro / "ws", nsweeps=1, progress=False)
        assert list(ro.iterdir()) == []
    finally:
        if root:
            subprocess.run(["umount", str(ro)], capture_output=True, check=False)
        else:
            ro.chmod(0o700)


def test_cli_exit_code_and_stderr(real_root, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "fd.cli", "prepare", "--dataroot",
                           str(real_root), "--version", "v9.9", "--out", str(tmp_path / "w")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"fd: error: unknown version 'v9.9' in {real_root.resolve()} (found: {REAL_VERSION})"]
    assert not (tmp_path / "w").exists()


def test_module_and_function_have_different_names(real_root, tmp_path):
    import pipeline.prepare as m  # the module, not a function rebound over it

    assert m.__name__ == "pipeline.prepare" and callable(m.prepare_workspace)
    with mock.patch("pipeline.prepare.prepare_workspace", return_value="patched"):
        assert m.prepare_workspace() == "patched"
    res = m.prepare_workspace(real_root, REAL_VERSION, tmp_path, nsweeps=1, progress=False)
    assert res.counts["samples"] == 41
    assert Workspace(tmp_path).dataroot == real_root.resolve()
