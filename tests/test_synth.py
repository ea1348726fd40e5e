"""fd synth: devkit loading, num_lidar_pts, chains, kinematics, determinism, motion mix."""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import FdInputError
from pipeline.geometry import bev_corners
from pipeline.io import read_table
from pipeline.prepare import prepare_workspace
from pipeline.synth import (
    LidarParams,
    MotionMix,
    SynthConfig,
    simulate_scene,
    splits_for,
    synthesize,
)
from pipeline.synth.agents import CAR, EGO, PED, _Candidate, _Roster
from pipeline.synth.collisions import Footprints
from pipeline.synth.config import KEYFRAME_EVERY, SWEEP_HZ
from pipeline.synth.labels import annotated_keyframes, annotation_velocity, keyframe_subclasses
from pipeline.synth.lidar import Lidar, SceneCaster
from pipeline.synth.writer import (
    LIDAR_TRANSLATION,
    dump_table,
    join_chunks,
    table_chunk,
    yaw_matrix,
)

TINY = SynthConfig(scenes=2, duration_s=4.0, seed=3, lidar=LidarParams(azimuth_steps=500))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "a"
    synthesize(TINY, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def nusc(tiny):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=TINY.version, dataroot=str(tiny), verbose=False)


def test_devkit_loads_all_tables(nusc, tiny):
    assert len(nusc.scene) == 2 and len(nusc.log) == 2 and len(nusc.map) == 2
    assert len(nusc.sample) == 2 * 9  # keyframes at 0, 0.5, … 4 s
    assert len(nusc.sample_data) == len(nusc.ego_pose) == 2 * 81
    assert {c["name"] for c in nusc.category} == {"vehicle.car", "human.pedestrian.adult"}
    assert {v["token"] for v in nusc.visibility} == {"1", "2", "3", "4"}
    assert {"vehicle.parked", "vehicle.moving", "pedestrian.moving", "pedestrian.standing"} <= {
        a["name"] for a in nusc.attribute}
    for m in nusc.map:
        assert (tiny / m["filename"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for sd in nusc.sample_data:
        assert sd["channel"] == "LIDAR_TOP"
        assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
        assert (tiny / sd["filename"]).is_file()
        assert len(sd["token"]) == 32 and int(sd["token"], 16) >= 0
    cs = nusc.calibrated_sensor[0]
    assert cs["translation"] == pytest.approx([0.943713, 0.0, 1.84023])
    assert splits_for(TINY) == {"train": ["synth-0000"], "val": ["synth-0001"]}
    assert splits_for(SynthConfig()) == {"train": [f"synth-{i:04d}" for i in range(16)],
                                         "val": [f"synth-{i:04d}" for i in range(16, 20)]}


def test_sweeps_20hz_every_10th_keyframe(nusc):
    for scene in nusc.scene:
        sample = nusc.get("sample", scene["first_sample_token"])
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        chain = [sd]
        while chain[-1]["next"]:
            chain.append(nusc.get("sample_data", chain[-1]["next"]))
        assert len(chain) == 81
        assert np.all(np.diff([c["timestamp"] for c in chain]) == 1_000_000 // SWEEP_HZ)
        assert [c["is_key_frame"] for c in chain] == [i % KEYFRAME_EVERY == 0 for i in range(81)]
        for i, c in enumerate(chain):  # a sweep belongs to the next keyframe's sample
            key = chain[-(-i // KEYFRAME_EVERY) * KEYFRAME_EVERY]
            assert c["sample_token"] == key["sample_token"]


def test_point_files(nusc, tiny):
    from nuscenes.utils.data_classes import LidarPointCloud

    counts = []
    for sd in nusc.sample_data[::7]:
        raw = np.fromfile(tiny / sd["filename"], dtype=np.float32).reshape(-1, 5)
        counts.append(len(raw))
        assert set(np.unique(raw[:, 4])) <= set(range(32))
        assert raw[:, 3].min() >= 0 and raw[:, 3].max() <= 255
        r = np.linalg.norm(raw[:, :3], axis=1)
        assert r.min() >= 0.9 and r.max() <= 80.5
        # ground at z = −1.84 m in the sensor frame: the lower quartile, and ≥ 30 % of the points
        # (the median is not: near parked cars and buildings about half the points are above)
        assert np.quantile(raw[:, 2], 0.25) == pytest.approx(-1.84, abs=0.05)
        assert np.mean(np.abs(raw[:, 2] + 1.84) < 0.1) > 0.3
        pc = LidarPointCloud.from_file(str(tiny / sd["filename"]))
        assert pc.points.shape == (4, len(raw))
    # 32 beams × 500 steps: half of nuScenes-like 20–35k points
    assert 9_000 < np.mean(counts) < 17_500


def test_num_lidar_pts_equals_points_in_box(nusc):
    """The devkit's own count: the box of `get_sample_data` (keyframe LiDAR frame) and
    `points_in_box` on the keyframe file's points, exactly, for every annotation."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    n_checked = n_nonzero = 0
    for sample in nusc.sample:
        sd_token = sample["data"]["LIDAR_TOP"]
        path, boxes, _ = nusc.get_sample_data(sd_token)
        pc = LidarPointCloud.from_file(path)
        assert len(boxes) == len(sample["anns"])
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            n = int(points_in_box(box, pc.points[:3]).sum())
            assert ann["num_lidar_pts"] == n, box.token
            assert ann["num_radar_pts"] == 0
            n_checked += 1
            n_nonzero += n > 0
    assert n_checked > 200 and n_nonzero > 0.6 * n_checked


def test_chains_and_instances(nusc):
    for scene in nusc.scene:
        tok, n = scene["first_sample_token"], 0
        prev = ""
        while tok:
            s = nusc.get("sample", tok)
            assert s["prev"] == prev and s["scene_token"] == scene["token"]
            prev, tok, n = tok, s["next"], n + 1
        assert n == scene["nbr_samples"] and prev == scene["last_sample_token"]
    for inst in nusc.instance:
        tok, seen, prev, times = inst["first_annotation_token"], 0, "", []
        while tok:
            ann = nusc.get("sample_annotation", tok)
            assert ann["prev"] == prev and ann["instance_token"] == inst["token"]
            times.append(nusc.get("sample", ann["sample_token"])["timestamp"])
            prev, tok, seen = tok, ann["next"], seen + 1
        assert seen == inst["nbr_annotations"] and prev == inst["last_annotation_token"]
        assert np.all(np.diff(times) == 500_000)  # consecutive keyframes, no gaps
    assert sum(i["nbr_annotations"] for i in nusc.instance) == len(nusc.sample_annotation)
    chained = [a["token"] for a in nusc.sample_annotation if a["prev"] or a["next"]][:50]
    assert np.isfinite(np.asarray([nusc.box_velocity(t) for t in chained])[:, :2]).all()


def test_annotation_kinematics_at_2hz(nusc):
    """Second differences of annotated centres (2 Hz) stay physical."""
    for inst in nusc.instance:
        tok, xy = inst["first_annotation_token"], []
        while tok:
            ann = nusc.get("sample_annotation", tok)
            xy.append(ann["translation"][:2])
            tok = ann["next"]
        xy = np.asarray(xy)
        if len(xy) >= 3:
            acc = np.linalg.norm(np.diff(xy, 2, axis=0), axis=1) / 0.25
            assert acc.max() < 4.5


@pytest.mark.parametrize("mix", list(MotionMix))
def test_kinematic_bounds_and_no_collisions(mix):
    cfg = SynthConfig(scenes=2, duration_s=20.0, motion_mix=mix, seed=1)
    for i in range(cfg.scenes):
        _, a = simulate_scene(cfg, i)
        dt = 1.0 / SWEEP_HZ
        moving = ~a.parked
        along = np.diff(a.speed[moving], axis=1) / dt
        assert np.abs(along).max() <= 3.5 + 1e-6
        yaw_rate = np.abs(np.diff(np.unwrap(a.yaw[moving], axis=1), axis=1)) / dt
        cars = a.kind[moving] != PED
        assert yaw_rate[cars].max() < 1.0
        lateral = yaw_rate * a.speed[moving][:, 1:]
        assert lateral[cars].max() < 3.5
        assert a.speed[a.kind == PED].max() <= 1.6 + 1e-9
        assert a.speed.min() >= 0.0
        # footprints never overlap (checked at every keyframe)
        for t in range(0, a.x.shape[1], KEYFRAME_EVERY):
            polys = shapely.polygons(bev_corners(a.x[:, t], a.y[:, t], a.size[:, 0], a.size[:, 1],
                                                 a.yaw[:, t]))
            tree = shapely.STRtree(polys)
            pairs = tree.query(polys, predicate="intersects")
            assert np.all(pairs[0] == pairs[1]), (i, t)


def _still(x0, y0, yaw0=0.0, w=2.0, l=4.0, n_sweeps=5, kind=CAR, useful=True):
    t = n_sweeps
    return _Candidate(kind, False, np.array([w, l, 1.5]), np.full(t, x0), np.full(t, y0),
                      np.full(t, yaw0), np.zeros(t), -1, useful)


def test_footprints_inflated_touching_collides():
    """2 × 4 m cars side by side, inflated by 0.3 m each side: 2.6 m wide footprints touch at
    a centre distance of 2.6 m (a collision: the test is inclusive) and are apart at 2.7 m;
    nose to tail they touch at 4.6 m."""
    fp = Footprints(5)
    a = _still(0.0, 0.0)
    assert not fp.collides(a.x, a.y, a.yaw, 2.0, 4.0)  # nothing accepted yet
    fp.add(a.x, a.y, a.yaw, 2.0, 4.0)
    for (x0, y0), hit in (((0.0, 2.6), True), ((0.0, 2.7), False), ((4.6, 0.0), True),
                          ((4.7, 0.0), False), ((0.0, -2.6), True), ((30.0, 0.0), False)):
        b = _still(x0, y0)
        assert fp.collides(b.x, b.y, b.yaw, 2.0, 4.0) == hit, (x0, y0)


def test_footprints_checked_at_10hz():
    """Only every second sweep (10 Hz) is checked: an agent on top of the accepted one at
    sweep 1 only does not collide, at sweep 2 it does."""
    fp = Footprints(5)
    a = _still(0.0, 0.0)
    fp.add(a.x, a.y, a.yaw, 2.0, 4.0)
    far, zero = np.full(5, 100.0), np.zeros(5)
    odd, even = far.copy(), far.copy()
    odd[1], even[2] = 0.0, 0.0
    assert not fp.collides(odd, zero, zero, 2.0, 4.0)
    assert fp.collides(even, zero, zero, 2.0, 4.0)


def test_roster_accepts_in_order_and_draws_only_while_short():
    """Candidates: 0 ok, 1 collides with 0, 2 useless, 3 ok, 4 ok, 5 never drawn. A quota of 3
    accepts 0, 3, 4 and draws 5 candidates; the sixth is never drawn."""
    cands = [_still(0.0, 0.0), _still(1.0, 0.0), _still(50.0, 0.0, useful=False),
             _still(20.0, 0.0), _still(40.0, 0.0), _still(60.0, 0.0)]
    drawn = []

    def gen():
        for i, c in enumerate(cands):
            drawn.append(i)
            yield c

    roster = _Roster(5)
    roster.fill(gen(), 3)
    assert [c.x[0] for c in roster.agents] == [0.0, 20.0, 40.0]
    assert drawn == [0, 1, 2, 3, 4]
    # running out of candidates ends the fill short of its quota
    roster.fill(iter([_still(80.0, 0.0)]), 5)
    assert [c.x[0] for c in roster.agents] == [0.0, 20.0, 40.0, 80.0]


def test_annotation_velocity_central_and_one_sided():
    """x = k² m at keyframe k (0.5 s apart), annotated at keyframes 1 … 3: one-sided at the
    chain ends, (4 − 1) / 0.5 = 6 and (9 − 4) / 0.5 = 10 m/s; central at k = 2: (9 − 1) / 1 =
    8 m/s; a lone annotation has no velocity (NaN)."""
    k = np.arange(5.0)
    x = np.stack([k * k, np.zeros(5)])
    y = np.zeros((2, 5))
    annotated = np.array([[False, True, True, True, False], [False, False, True, False, False]])
    v = annotation_velocity(x, y, annotated)
    assert v.shape == (2, 5, 2)
    assert v[0, 1:4, 0].tolist() == [6.0, 8.0, 10.0] and v[0, 1:4, 1].tolist() == [0.0] * 3
    assert np.isnan(v[1, 2]).all()


def _mix(mix: MotionMix, scenes: int):
    cfg = SynthConfig(scenes=scenes, motion_mix=mix, seed=11)
    counts, choices = collections.Counter(), collections.Counter()
    for i in range(scenes):
        _, a = simulate_scene(cfg, i)
        counts.update(keyframe_subclasses(a, annotated_keyframes(a, cfg), CAR))
        choices.update(a.choice[(a.kind == CAR) & ~a.parked & (a.choice >= 0) & (a.choice < 3)])
    n = sum(counts.values())
    return {k: v / n for k, v in counts.items()}, n, choices


def test_motion_mix_default_resembles_nuscenes():
    frac, n, _ = _mix(MotionMix.DEFAULT, 6)
    assert n > 1500
    # mostly parked, many straight, some non-linear (measured 2026-12-13: 78 / 13 / 9 %)
    assert 0.65 <= frac["static"] <= 0.85
    assert 0.08 <= frac["linear"] <= 0.25
    assert 0.03 <= frac["nonlinear"] <= 0.15


@pytest.mark.slow
def test_motion_mix_multimodal():
    frac, n, choices = _mix(MotionMix.MULTIMODAL, 6)
    assert n > 800
    assert frac["nonlinear"] >= 0.3 and frac["static"] <= 0.35
    total = sum(choices.values())  # straight / left / right at the first junction ahead
    assert all(choices[c] >= 0.2 * total for c in (0, 1, 2)), choices


@pytest.mark.slow
def test_same_seed_same_bytes_any_workers(tiny, tmp_path):
    other = tmp_path / "b"
    synthesize(TINY, other, workers=2, progress=False)
    files_a = sorted(p.relative_to(tiny) for p in tiny.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(other) for p in other.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 170
    for rel in files_a:
        assert (tiny / rel).read_bytes() == (other / rel).read_bytes(), rel


@pytest.mark.slow
def test_other_seed_differs_and_overwrite(tmp_path):
    small = SynthConfig(scenes=1, duration_s=3.5, seed=0, lidar=LidarParams(beams=4, azimuth_steps=64))
    synthesize(small, tmp_path, progress=False)
    first = (tmp_path / "v1.0-synth" / "sample_annotation.json").read_bytes()
    files = {p.name for p in (tmp_path / "sweeps" / "LIDAR_TOP").iterdir()}
    with pytest.raises(FdInputError, match="already exists"):
        synthesize(small, tmp_path, progress=False)
    synthesize(SynthConfig(scenes=1, duration_s=3.5, seed=5, lidar=small.lidar), tmp_path,
               overwrite=True, progress=False)
    assert (tmp_path / "v1.0-synth" / "sample_annotation.json").read_bytes() != first
    assert not (tmp_path / ".tmp-v1.0-synth").exists()
    # the old dataset's files are gone, only the new one's remain
    new_files = {p.name for p in (tmp_path / "sweeps" / "LIDAR_TOP").iterdir()}
    assert len(new_files) == len(files) and new_files != files


@pytest.mark.parametrize("kwargs", [{"scenes": 0}, {"duration_s": 1.0},
                                    {"lidar": LidarParams(beams=0)}, {"version": "../x"}])
def test_bad_input(tmp_path, kwargs):
    with pytest.raises(FdInputError):
        synthesize(SynthConfig(**kwargs), tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_prepare_reads_synth(tiny, tmp_path):
    """fd prepare's subclasses equal the ones computed from the simulation itself."""
    prepare_workspace(dataroot=tiny, version=TINY.version, out=tmp_path / "ws", progress=False)
    tracks = read_table(tmp_path / "ws" / "gt_tracks")
    cars = tracks.filter(pc.equal(tracks["class"], "car"))
    got = collections.Counter(v for v in cars["subclass"].to_pylist() if v is not None)
    want = collections.Counter()
    for i in range(TINY.scenes):
        _, a = simulate_scene(TINY, i)
        want.update(keyframe_subclasses(a, annotated_keyframes(a, TINY), CAR))
    assert got == want and sum(got.values()) > 0


def test_cli_preview_and_errors(tmp_path, capsys):
    from typer.testing import CliRunner

    from fd.cli import app, main

    runner = CliRunner()
    png = tmp_path / "p.png"
    res = runner.invoke(app, ["synth", "--preview", str(png), "--duration-s", "4"])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    for argv in (["synth", "--out", str(tmp_path / "d"), "--scenes", "0"], ["synth"]):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and err.startswith("fd: error: "), err
        assert "Traceback" not in err
    assert not (tmp_path / "d").exists()


def test_ego_not_annotated_and_attributes(nusc):
    names = {a["token"]: a["name"] for a in nusc.attribute}
    cats = {c["token"]: c["name"] for c in nusc.category}
    for ann in nusc.sample_annotation:
        cat = cats[nusc.get("instance", ann["instance_token"])["category_token"]]
        attr = names[ann["attribute_tokens"][0]]
        assert attr.split(".")[0] == ("vehicle" if cat == "vehicle.car" else "pedestrian")
        assert ann["visibility_token"] in {"1", "2", "3", "4"}
    _, a = simulate_scene(TINY, 0)
    assert not annotated_keyframes(a, TINY)[EGO].any()


# ------------------------------------------------------------------ speed-ups that must not change bytes


def test_cylinder_cells_hand_case():
    """A cylinder (radius 1 m, 1.5 m tall) 10 m ahead of a sensor 1.84 m up: elevations from
    atan2(−1.89, 9) = −11.86° to atan2(−0.34, 11) = −1.77° → beams 15…21 of 32 (−10.65° … −2.90°;
    beams 14 and 22 are −11.94° and −1.61°); azimuth ±asin(0.1) = ±5.74° → steps −16…16 of
    1000 (0.36° each, one step of slack either side)."""
    lidar = Lidar(LidarParams())
    origin = np.array([0.0, 0.0, 1.84])
    cover = lidar.cells(np.array([10.0]), np.array([0.0]), np.array([1.0]), np.array([1.5]),
                        origin, 0.0)
    assert cover.shape == (32, 1000) and cover.sum() == 7 * 33
    assert cover[15:22][:, list(range(-16, 17))].all()
    # turned by +90°, the same cylinder is at sensor azimuth −90° = step 750
    turned = lidar.cells(np.array([10.0]), np.array([0.0]), np.array([1.0]), np.array([1.5]),
                         origin, np.pi / 2)
    assert turned.sum() == 7 * 33 and turned[15:22, 734:767].all()
    # a cylinder around the sensor: every ray
    around = lidar.cells(np.array([0.5]), np.array([0.0]), np.array([1.0]), np.array([1.5]),
                         origin, 0.0)
    assert around.all()


def test_agent_ray_prefilter_keeps_every_agent_hit():
    """Rays outside `SceneCaster.agent_rays` cannot hit an agent (casting every ray against the
    agents' scene hits only selected rays), so casting the selection alone gives the same
    points; and the selection is a real filter."""
    config = SynthConfig(scenes=1, duration_s=4.0, seed=3)
    world, agents = simulate_scene(config, 0)
    lidar = Lidar(config.lidar)
    caster = SceneCaster(world, agents, lidar, nthreads=1)
    import open3d as o3d

    n_hit = n_sel = n_rays = 0
    for t in range(0, config.n_sweeps, 8):
        r_e = yaw_matrix(float(agents.yaw[EGO, t]))
        origin = np.array([agents.x[EGO, t], agents.y[EGO, t], 0.0]) + r_e @ np.asarray(LIDAR_TRANSLATION)
        rot = r_e @ yaw_matrix(-np.pi / 2)
        d = np.hypot(agents.x[:, t] - origin[0], agents.y[:, t] - origin[1])
        near = np.flatnonzero((d < 90.0) & (agents.kind != EGO))
        caster._build(t, near)
        rays = np.empty((len(lidar.dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = lidar.dirs32 @ rot.T.astype(np.float32)
        t_dyn = caster._scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
        sel = caster.agent_rays(t, near, origin, float(np.arctan2(rot[1, 0], rot[0, 0])))
        hit = np.flatnonzero(np.isfinite(t_dyn))
        assert np.isin(hit, sel).all(), t
        n_hit, n_sel, n_rays = n_hit + len(hit), n_sel + len(sel), n_rays + len(rays)
    assert n_hit > 10_000 and n_sel < 0.5 * n_rays


_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=8)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.lists(st.dictionaries(st.text(max_size=5), _json, max_size=4), max_size=4),
                max_size=4))
def test_table_chunks_join_to_the_same_json(scenes):
    """Tables encoded per scene in the workers and joined are byte-identical to one dump."""
    joined = join_chunks([table_chunk(records) for records in scenes])
    assert joined == dump_table([r for records in scenes for r in records])


def test_table_chunks_hand_case():
    assert table_chunk([]) == "" and join_chunks(["", ""]) == dump_table([]) == b"[]\n"
    a, b = [{"t": "x", "v": [1.5, 2]}], [{}, {"e": []}]
    assert join_chunks([table_chunk(a), "", table_chunk(b)]) == (
        b'[\n{\n"t": "x",\n"v": [\n1.5,\n2\n]\n},\n{},\n{\n"e": []\n}\n]\n')
