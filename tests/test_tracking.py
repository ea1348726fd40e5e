"""`fd track` (baselines/tracking.py): CenterPoint's greedy rule on hand-made scenes, ground
truth as detections on the real scene, coverage breaks and bad input."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from baselines.tracking import (
    TRACKS,
    TrackerConfig,
    greedy_assign,
    oracle_tracks,
    track,
    tracks_as_detections,
    write_tracks,
)
from pipeline.errors import FdInputError
from pipeline.io import read_table, write_parquet_atomic
from pipeline.schemas import DETECTIONS, with_covered_samples


def samples_table(n: int, scene: str = "s", dt_s: float = 0.5) -> pa.Table:
    toks = [f"{scene}-{i}" for i in range(n)]
    return pa.table({
        "sample_token": toks, "scene_token": [scene] * n, "scene_name": [scene] * n,
        "split": ["val"] * n, "timestamp_us": [int(i * dt_s * 1e6) for i in range(n)],
        "frame_idx": pa.array(range(n), pa.int32()),
        "prev_token": [""] + toks[:-1], "next_token": toks[1:] + [""],
    })


def det_table(rows: list[tuple]) -> pa.Table:
    """rows: (sample_token, detection_id, class, x, y, vx, vy, score)."""
    cols = {n: [] for n in DETECTIONS.names}
    for tok, did, cls, x, y, vx, vy, score in rows:
        vals = dict(method="m", sample_token=tok, detection_id=did, **{"class": cls}, x_m=x,
                    y_m=y, z_m=0.0, w_m=1.0, l_m=2.0, h_m=1.5, yaw_rad=0.0, vx_mps=vx,
                    vy_mps=vy, score=score)
        for n in DETECTIONS.names:
            cols[n].append(vals[n])
    return pa.Table.from_pydict(cols, schema=DETECTIONS)


def ids(tracks: pa.Table) -> dict[tuple[str, int], int]:
    return {(r["sample_token"], r["detection_id"]): r["track_id"] for r in tracks.to_pylist()}


def test_greedy_assign_rows_in_priority_order():
    inf = np.inf
    d = np.array([[1.0, 0.5], [0.2, inf], [inf, inf]])
    # row 0 takes column 1 (its nearest); row 1 then column 0; row 2 has none
    assert greedy_assign(d).tolist() == [1, 0, -1]
    assert greedy_assign(np.array([[0.3], [0.1]])).tolist() == [0, -1]  # first row wins
    assert greedy_assign(np.zeros((2, 0))).tolist() == [-1, -1]


def test_two_objects_crossing_keep_their_tracks():
    """A moves +x, B moves −x 0.1 m beside it; they pass each other between frames 1 and 2.
    Cast back by their velocities, each detection lands on its own previous centre."""
    rows = []
    for f in range(5):
        rows.append((f"s-{f}", 0, "pedestrian", -1.125 + 0.75 * f, 0.0, 1.5, 0.0, 0.9))
        rows.append((f"s-{f}", 1, "pedestrian", 1.125 - 0.75 * f, 0.1, -1.5, 0.0, 0.8))
    t, summary = track(det_table(rows), samples_table(5))
    got = ids(t)
    assert {got[(f"s-{f}", 0)] for f in range(5)} == {0}
    assert {got[(f"s-{f}", 1)] for f in range(5)} == {1}
    assert summary.tracks == 2 and summary.detections == 10 and summary.breaks == 0
    first = t.filter(pc.equal(t.column("sample_token"), "s-4")).to_pylist()
    assert [(r["track_index"], r["age_frames"], r["gap_frames"]) for r in first] == [(4, 4, 0)] * 2
    # with their velocities zeroed, the nearest previous centre is the other object's
    still = [r[:5] + (0.0, 0.0, r[7]) for r in rows]
    swapped = ids(track(det_table(still), samples_table(5))[0])
    assert swapped[("s-2", 0)] == swapped[("s-1", 1)]  # A at frame 2 takes B's track


def test_missed_frame_bridged_by_max_age():
    """A car seen at frames 0, 1, 3 (frame 2 is covered: another object is there)."""
    rows = [(f"s-{f}", 0, "car", 5.0 * f, 0.0, 10.0, 0.0, 0.9) for f in (0, 1, 3)]
    rows += [(f"s-{f}", 1, "car", 50.0, 50.0, 0.0, 0.0, 0.5) for f in range(4)]
    t, _ = track(det_table(rows), samples_table(4), TrackerConfig(max_age=3))
    got = ids(t)
    assert got[("s-0", 0)] == got[("s-1", 0)] == got[("s-3", 0)]
    row = t.filter(pc.and_(pc.equal(t.column("sample_token"), "s-3"),
                           pc.equal(t.column("detection_id"), 0))).to_pylist()[0]
    assert (row["track_index"], row["age_frames"], row["gap_frames"]) == (2, 3, 1)
    # max_age 2: a track coasts one keyframe only when its age (1 after a match) is below 2
    assert ids(track(det_table(rows), samples_table(4), TrackerConfig(max_age=2))[0]) == got
    broken = ids(track(det_table(rows), samples_table(4), TrackerConfig(max_age=1))[0])
    assert broken[("s-3", 0)] != broken[("s-1", 0)]
    # two missed keyframes need max_age 3
    rows2 = [r for r in rows if r[0] != "s-1" or r[1] != 0]
    rows2 = [(f"s-{f}", 0, "car", 5.0 * f, 0.0, 10.0, 0.0, 0.9) if r[1] == 0 else r
             for f, r in zip([0, 3, 0, 0, 0, 0], rows2)]
    kept = ids(track(det_table(rows2), samples_table(4), TrackerConfig(max_age=3))[0])
    assert kept[("s-0", 0)] == kept[("s-3", 0)]
    lost = ids(track(det_table(rows2), samples_table(4), TrackerConfig(max_age=2))[0])
    assert lost[("s-0", 0)] != lost[("s-3", 0)]


def test_class_never_joins_another_class_track_and_distance_gate():
    rows = [("s-0", 0, "car", 0.0, 0.0, 0.0, 0.0, 0.9),
            ("s-1", 0, "pedestrian", 0.0, 0.0, 0.0, 0.0, 0.9),  # same place, other class
            ("s-1", 1, "car", 4.0, 0.0, 0.0, 0.0, 0.5),  # exactly at the 4 m gate: matches
            ("s-2", 0, "pedestrian", 1.01, 0.0, 0.0, 0.0, 0.9)]  # beyond the 1 m gate
    got = ids(track(det_table(rows), samples_table(3))[0])
    assert got[("s-1", 0)] != got[("s-0", 0)]
    assert got[("s-1", 1)] == got[("s-0", 0)]
    assert got[("s-2", 0)] not in {got[("s-1", 0)], got[("s-0", 0)]}


def test_higher_score_takes_the_track():
    rows = [("s-0", 0, "car", 0.0, 0.0, 0.0, 0.0, 0.9),
            ("s-1", 0, "car", 1.0, 0.0, 0.0, 0.0, 0.3),  # nearer (1 m) but lower score
            ("s-1", 1, "car", 2.0, 0.0, 0.0, 0.0, 0.8)]
    got = ids(track(det_table(rows), samples_table(2))[0])
    assert got[("s-1", 1)] == got[("s-0", 0)] != got[("s-1", 0)]


def test_uncovered_keyframe_breaks_tracks():
    rows = [(f"s-{f}", 0, "car", 0.0, 0.0, 0.0, 0.0, 0.9) for f in (0, 2)]
    covered = {"s-0", "s-2"}
    t, summary = track(det_table(rows), samples_table(3), covered=covered)
    assert summary.breaks == 1 and summary.tracks == 2
    t, summary = track(det_table(rows), samples_table(3), covered=covered | {"s-1"})
    assert summary.breaks == 0 and summary.tracks == 1


def test_ground_truth_as_detections_one_track_per_instance(real_workspace, tmp_path):
    """On the real scene: each annotated instance, its step-0 boxes as detections (velocity 0
    where the devkit has none), forms exactly one track — no switch, no fragment."""
    w = shutil.copytree(real_workspace, tmp_path / "real")
    tr = read_table(w / "gt_tracks")
    bx = read_table(w / "gt_boxes")
    bx = bx.filter(pc.equal(bx.column("step"), 0))
    key = pc.binary_join_element_wise(bx.column("sample_token"), bx.column("instance_token"), "|")
    tkey = pc.binary_join_element_wise(tr.column("sample_token"), tr.column("instance_token"), "|")
    cls = pc.take(tr.column("class"), pc.index_in(key, value_set=tkey))
    n = bx.num_rows
    det = pa.table({
        "method": ["gt"] * n, "sample_token": bx.column("sample_token"),
        "detection_id": pa.array(np.arange(n)), "class": cls,
        **{c: pc.fill_null(bx.column(c), 0.0) for c in ("x_m", "y_m", "z_m", "w_m", "l_m",
                                                         "h_m", "yaw_rad", "vx_mps", "vy_mps")},
        "score": pa.array(np.ones(n)),
    }).cast(DETECTIONS)
    write_parquet_atomic(with_covered_samples(det, read_table(w / "samples").column(
        "sample_token").to_pylist()), w / "detections" / "gt.parquet")
    path, tracks, summary = write_tracks(w, "gt")
    assert path == w / "tracks" / "gt-track.parquet" and tracks.schema.equals(TRACKS)
    assert read_table(path).num_rows == n and summary.breaks == 0
    inst = dict(zip(range(n), bx.column("instance_token").to_pylist()))
    pairs = {(inst[r["detection_id"]], r["track_id"]) for r in tracks.to_pylist()}
    n_inst = len(set(inst.values()))
    assert len({p[0] for p in pairs}) == len(pairs) == n_inst  # no fragment, no switch
    assert summary.tracks == n_inst


def test_bad_input(tmp_path):
    rows = [("s-0", 0, "car", 0.0, 0.0, None, 0.0, 0.9)]
    with pytest.raises(FdInputError, match="without velocity"):
        track(det_table(rows), samples_table(1))
    with pytest.raises(FdInputError, match="not in the samples table"):
        track(det_table([("x-0", 0, "car", 0.0, 0.0, 0.0, 0.0, 0.9)]), samples_table(1))
    two = pa.concat_tables([det_table([("s-0", 0, "car", 0, 0, 0, 0, 0.9)]),
                            det_table([("s-0", 1, "car", 0, 0, 0, 0, 0.9)]).set_column(
                                0, "method", pa.array(["other"]))])
    with pytest.raises(FdInputError, match="track one method"):
        track(two, samples_table(1))
    with pytest.raises(FdInputError, match="max_age"):
        TrackerConfig(max_age=0)


def _gt(rows: list[tuple]) -> tuple[pa.Table, pa.Table]:
    """rows: (sample_token, instance, class, x, y) → (gt_tracks, gt_boxes step 0)."""
    tr = pa.table({"sample_token": [r[0] for r in rows], "instance_token": [r[1] for r in rows],
                   "class": [r[2] for r in rows]})
    bx = pa.table({"sample_token": [r[0] for r in rows], "instance_token": [r[1] for r in rows],
                   "step": pa.array([0] * len(rows), pa.int8()),
                   "x_m": [float(r[3]) for r in rows], "y_m": [float(r[4]) for r in rows]})
    return tr, bx


def test_oracle_tracks_take_ground_truth_identities():
    """Two cars 3 m apart swap nothing: each detection joins the object it lies within 2 m of;
    a far false positive and a second detection of a taken object are tracks of their own."""
    gt = [(f"s-{f}", inst, "car", x + f, 0.0) for f in range(3) for inst, x in (("a", 0), ("b", 3))]
    tr, bx = _gt(gt)
    rows = [(f"s-{f}", i, "car", x + f + 0.5, 0.3, 0.0, 0.0, 0.9 - 0.1 * i)
            for f in range(3) for i, x in ((0, 3), (1, 0))]
    rows += [("s-1", 7, "car", 40.0, 0.0, 0.0, 0.0, 0.99),  # false positive
             ("s-2", 8, "car", 2.9 + 0.1, 0.0, 0.0, 0.0, 0.1)]  # a second box on b, lower score
    t, summary = oracle_tracks(det_table(rows), samples_table(3), tr, bx)
    got = ids(t)
    # tracks are numbered by first appearance, then by object (a before b)
    assert {got[(f"s-{f}", 1)] for f in range(3)} == {0}  # detection 1 lies on a
    assert {got[(f"s-{f}", 0)] for f in range(3)} == {1}  # detection 0 lies on b
    assert got[("s-1", 7)] == 2 and got[("s-2", 8)] == 3
    assert summary.tracks == 4
    last = t.filter(pc.equal(t.column("sample_token"), "s-2")).to_pylist()
    assert [(r["detection_id"], r["track_index"], r["age_frames"]) for r in last] == [
        (0, 2, 2), (1, 2, 2), (8, 0, 0)]


def test_tracks_as_detections_velocity_from_the_track():
    rows = [(f"s-{f}", 0, "car", 5.0 * f, 1.0 * f, 9.0, 9.0, 0.9) for f in (0, 1, 3)]
    t, _ = track(det_table(rows), samples_table(4, dt_s=0.5),
                 TrackerConfig(max_dist_car_m=20.0), covered={"s-0", "s-1", "s-2", "s-3"})
    det = tracks_as_detections(t, samples_table(4, dt_s=0.5))
    v = {r["sample_token"]: (r["vx_mps"], r["vy_mps"]) for r in det.to_pylist()}
    assert v["s-0"] == (9.0, 9.0)  # a track's first row keeps the detected velocity
    assert v["s-1"] == pytest.approx((10.0, 2.0))  # 5 m and 1 m in 0.5 s
    assert v["s-3"] == pytest.approx((10.0, 2.0))  # 10 m and 2 m over the 1 s gap
    assert det.schema.equals(DETECTIONS)
