"""`fd evaluate --bootstrap`: cluster resamples recomputed exactly, intervals, paired
differences, seeds and bad values (docs/metric.md "Bootstrap intervals")."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import pipeline.evaluate.bootstrap as bootstrap_mod
from fd.cli import main
from pipeline.errors import FdInputError
from pipeline.evaluate import GroundTruth, evaluate, make_config
from pipeline.evaluate.bootstrap import cluster_ids
from pipeline.evaluate.config import BootstrapUnit, make_bootstrap
from pipeline.io import write_parquet_atomic
from pipeline.schemas import GT_BOXES, GT_TRACKS, PREDICTIONS
from tests.evaluate_fixtures import STEP_US

PER_SCENE = 3


def random_world(n_scenes: int, seed: int, methods=("a", "b"), classes=("car", "pedestrian")):
    """(samples, gt_tracks, gt_boxes, predictions): n_scenes × PER_SCENE keyframes, a few GT
    objects per keyframe (static, straight, turning; some with short futures), per method
    noisy copies of most of them with 3 hypotheses and false positives; distinct scores."""
    rng = np.random.default_rng(seed)
    n = n_scenes * PER_SCENE
    tok = [f"s{i:03d}" for i in range(n)]
    scene = [i // PER_SCENE for i in range(n)]
    samples = pa.table({
        "sample_token": tok, "scene_token": [f"scene{s}" for s in scene],
        "split": ["val"] * n, "timestamp_us": pa.array([i * STEP_US for i in range(n)]),
        "next_token": [tok[i + 1] if i + 1 < n and scene[i + 1] == scene[i] else ""
                       for i in range(n)],
        "ego_x_m": [0.0] * n, "ego_y_m": [0.0] * n})
    tr = {f.name: [] for f in GT_TRACKS}
    bx = {f.name: [] for f in GT_BOXES}
    pr = {f.name: [] for f in PREDICTIONS}
    steps = np.arange(7)
    for s in range(n):
        for j in range(int(rng.integers(1, 5))):
            cls = classes[int(rng.integers(len(classes)))]
            xy0 = rng.uniform(-30, 30, 2)
            speed = float(rng.choice([0.0, 0.0, 1.5, 6.0]))
            yaw = float(rng.uniform(-np.pi, np.pi))
            turn = float(rng.choice([0.0, 0.0, 0.5]))
            hd = yaw + turn * steps
            d = np.stack([np.cos(hd), np.sin(hd)], -1) * speed * 0.5
            xy = xy0 + np.concatenate([np.zeros((1, 2)), np.cumsum(d[:-1], 0)])
            avail = 7 if rng.random() < 0.85 else int(rng.integers(1, 7))
            inst = f"i{s}-{j}"
            size = (1.9, 4.5) if cls == "car" else (0.6, 0.6)
            tr["sample_token"].append(tok[s]); tr["instance_token"].append(inst)
            tr["annotation_token"].append(inst); tr["category"].append(
                "vehicle.car" if cls == "car" else "human.pedestrian.adult")
            tr["class"].append(cls); tr["num_lidar_pts"].append(int(rng.integers(0, 30) > 0))
            tr["num_radar_pts"].append(0); tr["visibility"].append(4)
            tr["ego_dist_m"].append(float(np.hypot(*xy0))); tr["steps_available"].append(avail)
            tr["annotations_after"].append(avail + 3); tr["complete"].append(avail == 7)
            tr["subclass"].append(None)
            for k in range(avail):
                bx["sample_token"].append(tok[s]); bx["instance_token"].append(inst)
                bx["step"].append(k); bx["annotation_token"].append(f"{inst}-{k}")
                bx["timestamp_us"].append((s + k) * STEP_US)
                bx["x_m"].append(float(xy[k, 0])); bx["y_m"].append(float(xy[k, 1]))
                bx["z_m"].append(0.0); bx["w_m"].append(size[0]); bx["l_m"].append(size[1])
                bx["h_m"].append(1.5); bx["yaw_rad"].append(float(hd[k]))
                bx["vx_mps"].append(float(np.cos(yaw) * speed) if k == 0 else None)
                bx["vy_mps"].append(float(np.sin(yaw) * speed) if k == 0 else None)
            for m in methods:
                if rng.random() < 0.2:
                    continue
                score = float(rng.uniform(0.2, 1.0))
                for h in range(3):
                    noise = rng.normal(0, 0.3, (1, 2)) + rng.normal(0, 0.4, (7, 2)) * steps[:, None] / 6
                    _pred(pr, m, tok[s], j, h, cls,
                          xy + noise, score, score - 0.01 * h, size)
        for m in methods:  # false positives
            for f in range(int(rng.integers(1, 3))):
                cls = classes[int(rng.integers(len(classes)))]
                p0 = rng.uniform(-30, 30, 2)
                _pred(pr, m, tok[s], 1000 + f, 0, cls, p0 + rng.normal(0, 1, 2) * steps[:, None] / 3,
                      float(rng.uniform(0.0, 0.8)), None, (1.9, 4.5))
    preds = pa.Table.from_pydict(pr, schema=PREDICTIONS)
    return samples, pa.Table.from_pydict(tr, schema=GT_TRACKS), \
        pa.Table.from_pydict(bx, schema=GT_BOXES), preds


def _pred(pr, method, token, det, hyp, cls, xy, score, fscore, size):
    for k in range(7):
        pr["method"].append(method); pr["sample_token"].append(token)
        pr["detection_id"].append(det); pr["hypothesis"].append(hyp); pr["step"].append(k)
        pr["class"].append(cls); pr["x_m"].append(float(xy[k, 0])); pr["y_m"].append(float(xy[k, 1]))
        pr["z_m"].append(0.0); pr["w_m"].append(size[0]); pr["l_m"].append(size[1])
        pr["h_m"].append(1.5); pr["yaw_rad"].append(0.0); pr["vx_mps"].append(None)
        pr["vy_mps"].append(None); pr["detection_score"].append(score)
        pr["forecast_score"].append(score if fscore is None else fscore)


def duplicated(world, counts):
    """The world with scene c's keyframes repeated counts[c] times (copy r of sample t is
    `t~r`, in a scene of its own): what one resample with these cluster weights evaluates."""
    samples, tracks, boxes, preds = world
    scene_of = dict(zip(samples["sample_token"].to_pylist(),
                        [int(s[5:]) for s in samples["scene_token"].to_pylist()]))

    def copies(table, token_cols=("sample_token",), extra=()):
        rows = table.to_pylist()
        out = []
        for c, w in enumerate(counts):
            for r in range(w):
                for row in rows:
                    if scene_of[row["sample_token"]] != c:
                        continue
                    row = dict(row)
                    for col in token_cols + extra:
                        if row[col]:
                            row[col] = f"{row[col]}~{r}"
                    out.append(row)
        return pa.Table.from_pylist(out, schema=table.schema)

    return (copies(samples, ("sample_token", "scene_token", "next_token")),
            copies(tracks), copies(boxes), copies(preds))


def run(world, config, **kw):
    samples, tracks, boxes, preds = world
    return evaluate(GroundTruth.from_tables(samples, tracks, boxes), preds, config, **kw)


def rows_by_key(table):
    return {(r["method"], r["class"], r["subclass"], r["metric"], r["k"], r["threshold_m"]): r
            for r in table.to_pylist()}


def fixed_weights(monkeypatch, counts):
    """Make every resample the cluster weights `counts` (so ci_low = ci_high = its value)."""
    monkeypatch.setattr(bootstrap_mod, "draw_weights",
                        lambda c, cfg: np.tile(np.asarray(counts, np.int64), (cfg.resamples, 1)))


@pytest.mark.parametrize("profile", ["paper", "reference"])
def test_each_resample_is_the_evaluation_of_the_duplicated_keyframes(monkeypatch, profile):
    world = random_world(4, seed=3)
    config = make_config(profile, ks=(1, 3), bootstrap=make_bootstrap(2, seed=0))
    for counts in ([1, 1, 1, 1], [2, 0, 1, 1], [0, 0, 4, 0], [0, 3, 0, 1], [1, 2, 0, 1]):
        fixed_weights(monkeypatch, counts)
        got = rows_by_key(run(world, config).metrics)
        want = rows_by_key(run(duplicated(world, counts), make_config(profile, ks=(1, 3))).metrics)
        assert got.keys() == want.keys()
        n_checked = 0
        for key, w in want.items():
            g = got[key]
            if g["value"] is None:
                assert g["ci_low"] is None and g["se"] is None
                continue
            if w["value"] is None:  # undefined on this resample: no interval
                assert g["ci_low"] is None and g["ci_high"] is None, (counts, key)
                continue
            assert g["ci_low"] == pytest.approx(w["value"], abs=1e-12), (counts, key)
            assert g["ci_high"] == g["ci_low"] and g["se"] == 0.0
            n_checked += 1
        assert n_checked > 400, n_checked


@pytest.mark.parametrize("n_scenes", [2, 3])
def test_interval_matches_the_enumerated_bootstrap_distribution(n_scenes):
    """With 2 or 3 clusters every multinomial outcome has probability ≥ 1/27 > 2.5 %, so the
    95 % percentile interval of many resamples is [min, max] of the values of all outcomes,
    each the evaluation of its duplicated keyframes; the standard error is the exact
    distribution's within Monte-Carlo error."""
    world = random_world(n_scenes, seed=11, methods=("a",), classes=("car",))
    res = run(world, make_config(ks=(1,), bootstrap=make_bootstrap(4000, seed=5)))
    got = rows_by_key(res.metrics)
    outcomes = [c for c in itertools.product(range(n_scenes + 1), repeat=n_scenes)
                if sum(c) == n_scenes]
    prob = np.array([math.factorial(n_scenes) / math.prod(math.factorial(x) for x in c)
                     / n_scenes ** n_scenes for c in outcomes])
    assert prob.sum() == pytest.approx(1.0) and prob.min() > 0.025
    values = [rows_by_key(run(duplicated(world, c), make_config(ks=(1,))).metrics)
              for c in outcomes]
    checked = 0
    for key in got:
        if key[3] not in ("AP_det", "AP_f") or got[key]["value"] is None:
            continue
        v = np.array([vals[key]["value"] for vals in values])
        assert got[key]["ci_low"] == pytest.approx(v.min(), abs=1e-12), key
        assert got[key]["ci_high"] == pytest.approx(v.max(), abs=1e-12), key
        sd = math.sqrt(float(prob @ (v - prob @ v) ** 2))
        assert got[key]["se"] == pytest.approx(sd, rel=0.08, abs=1e-9), key
        checked += 1
    assert checked >= 20 and len(set(np.round([got[k]["ci_low"] for k in got
                                               if got[k]["ci_low"] is not None], 9))) > 3


def test_point_estimate_unchanged_to_the_last_bit():
    world = random_world(5, seed=2)
    plain = run(world, make_config())
    boot = run(world, make_config(bootstrap=make_bootstrap(50, seed=1)))
    assert plain.metrics["value"].equals(boot.metrics["value"])
    assert plain.metrics.drop_columns(["ci_low", "ci_high", "se"]).equals(
        boot.metrics.drop_columns(["ci_low", "ci_high", "se"]))
    assert plain.metrics["ci_low"].null_count == plain.metrics.num_rows
    assert plain.differences is None
    assert boot.metrics["ci_low"].null_count < boot.metrics.num_rows


def test_all_ones_weights_reproduce_the_point_estimate(monkeypatch):
    world = random_world(4, seed=8)
    fixed_weights(monkeypatch, [1, 1, 1, 1])
    for r in run(world, make_config(bootstrap=make_bootstrap(2))).metrics.to_pylist():
        if r["ci_low"] is not None:
            assert r["ci_low"] == pytest.approx(r["value"], abs=1e-12)


def test_a_method_against_itself_differs_by_exactly_zero():
    samples, tracks, boxes, preds = random_world(4, seed=4, methods=("a",))
    twin = pa.concat_tables([preds, preds.set_column(0, "method", pa.array(
        ["twin"] * preds.num_rows, pa.string()))])
    res = run((samples, tracks, boxes, twin), make_config(bootstrap=make_bootstrap(300, seed=2)))
    d = res.differences.to_pylist()
    assert d and {r["method"] for r in d} == {"a", "twin"}
    ap = [r for r in d if r["metric"] in ("AP_det", "AP_f")]
    assert ap and all(r["value"] == 0.0 and r["ci_low"] == 0.0 and r["ci_high"] == 0.0
                      and r["se"] == 0.0 for r in ap)
    # while each method alone has a non-degenerate interval
    m = [r for r in res.metrics.to_pylist() if r["method"] == "a" and r["metric"] == "AP_f"
         and r["subclass"] == "all" and r["threshold_m"] is None]
    assert all(r["ci_high"] - r["ci_low"] > 0.01 for r in m)


def test_paired_difference_is_narrower_than_the_two_intervals():
    """b = a without a fifth of its detections: the two share every scene's difficulty, so
    their paired difference varies far less than either."""
    samples, tracks, boxes, preds = random_world(8, seed=6, methods=("a",))
    keep = pa.array(np.random.default_rng(0).random(preds.num_rows // 7).repeat(7) > 0.2)
    b = preds.filter(keep).set_column(0, "method", pa.array(["b"] * int(keep.true_count)))
    res = run((samples, tracks, boxes, pa.concat_tables([preds, b])),
              make_config(bootstrap=make_bootstrap(400, seed=3)))
    m = rows_by_key(res.metrics)
    checked = 0
    for r in res.differences.to_pylist():
        if r["metric"] != "AP_f" or r["subclass"] != "all" or r["se"] is None:
            continue
        a = m[(r["method"], r["class"], "all", "AP_f", r["k"], None)]
        o = m[(r["versus"], r["class"], "all", "AP_f", r["k"], None)]
        assert r["value"] == pytest.approx(a["value"] - o["value"], abs=1e-15)
        assert r["se"] < 0.7 * math.hypot(a["se"], o["se"])
        checked += 1
    assert checked == 8  # 2 directions × 2 classes × K = 1, 5


def test_segments_are_contiguous_keyframes_of_one_scene():
    samples = random_world(2, seed=1)[0]  # 2 scenes × 3 keyframes
    gt = GroundTruth.from_tables(samples, *random_world(2, seed=1)[1:3])
    s = gt.samples
    every = np.ones(s.tokens.size, bool)
    seg2 = cluster_ids(s, every, make_bootstrap(10, BootstrapUnit.SEGMENT, 2))
    assert seg2[1] == 4 and seg2[0].tolist() == [0, 0, 1, 2, 2, 3]
    assert cluster_ids(s, every, make_bootstrap(10, BootstrapUnit.SCENE))[0].tolist() == \
        [0, 0, 0, 1, 1, 1]
    assert cluster_ids(s, every, make_bootstrap(10))[0].tolist() == [0, 0, 0, 1, 1, 1]  # 8 > 3
    one = np.zeros(s.tokens.size, bool)
    one[:3] = True
    with pytest.raises(FdInputError, match="1 cluster"):
        cluster_ids(s, one, make_bootstrap(10, BootstrapUnit.SCENE))


def fd(argv, capsys) -> tuple[int, str]:
    """Run the CLI in-process: (exit code, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    return exc.value.code, capsys.readouterr().err


def _write_world(tmp_path, world):
    ws = tmp_path / "ws"
    for name, t in zip(("samples", "gt_tracks", "gt_boxes"), world[:3]):
        write_parquet_atomic(t, ws / name / "t.parquet")
    write_parquet_atomic(world[3], ws / "predictions" / "p.parquet")
    return ws


def test_cli_same_seed_same_bytes_and_differences_table(tmp_path, capsys):
    ws = _write_world(tmp_path, random_world(4, seed=9))
    outs = []
    for name, seed in (("e1", 7), ("e2", 7), ("e3", 8)):
        out = tmp_path / name
        code, err = fd(["evaluate", "--data", ws, "--predictions", ws / "predictions",
                        "--bootstrap", 200, "--seed", seed, "--out", out], capsys)
        assert code == 0, err
        outs.append(out)
    for f in ("metrics.parquet", "metric_differences.parquet"):
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes()
    a, c = (pq.read_table(o / "metrics.parquet") for o in (outs[0], outs[2]))
    assert a["value"].equals(c["value"]) and not a["ci_low"].equals(c["ci_low"])
    d = pq.read_table(outs[0] / "metric_differences.parquet")
    assert set(d["method"].to_pylist()) == {"a", "b"} and d.num_rows > 0


@pytest.mark.parametrize("args, message", [
    (["--bootstrap", "-1"], "--bootstrap must be 0 (off) or 2"),
    (["--bootstrap", "10001"], "--bootstrap must be 0 (off) or 2"),
    (["--bootstrap", "1"], "--bootstrap must be 0 (off) or 2"),
    (["--bootstrap", "10", "--segment-length", "0"], "--segment-length must be"),
    (["--bootstrap", "10", "--bootstrap-unit", "sample"], "--bootstrap-unit"),
    (["--bootstrap", "10", "--seed", "-3"], "--seed must be"),
])
def test_cli_bad_values_one_line_exit_2_nothing_written(tmp_path, capsys, args, message):
    ws = _write_world(tmp_path, random_world(2, seed=1))
    out = tmp_path / "e"
    code, err = fd(["evaluate", "--data", ws, "--predictions", ws / "predictions", *args,
                    "--out", out], capsys)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("unit", [["--bootstrap-unit", "scene"],
                                  ["--bootstrap-unit", "segment", "--segment-length", "3"]])
def test_cli_one_cluster_is_an_error(tmp_path, capsys, unit):
    ws = _write_world(tmp_path, random_world(1, seed=1))  # one scene of 3 keyframes
    out = tmp_path / "e"
    code, err = fd(["evaluate", "--data", ws, "--predictions", ws / "predictions",
                    "--bootstrap", 10, *unit, "--out", out], capsys)
    assert code == 2 and "1 cluster" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_reports_show_intervals_and_paired_deltas(tmp_path, capsys):
    """`fd report --table results --ci` prints value [low, high] from the metrics; the ablation
    table prints each variant's Δ to the base with its paired interval from
    metric_differences and marks the K where it excludes 0; `fd query` reads the table."""
    import csv
    import io

    from pipeline.evaluate import evaluate_workspace
    from pipeline.methods import record_methods
    from reports.query import OutputFormat, query_workspace
    from reports.render import ReportFormat, ReportTable, report_table

    samples, tracks, boxes, preds = random_world(10, seed=21, methods=("base",))
    rng = np.random.default_rng(1)
    keep = pa.array(rng.random(preds.num_rows // 7).repeat(7) > 0.85)
    worse = preds.filter(keep).set_column(0, "method", pa.array(["worse"] * keep.true_count))
    twin = preds.set_column(0, "method", pa.array(["twin"] * preds.num_rows))
    ws = _write_world(tmp_path, (samples, tracks, boxes, pa.concat_tables([preds, worse, twin])))
    res = evaluate_workspace(ws, ws / "predictions", bootstrap=make_bootstrap(300, seed=4),
                             out=ws / "eval")
    base_cfg = {"train": {"seed": 0}, "decode": {"rank": "last"}}
    for m, cfg, role in (("base", base_cfg, "base"),
                         ("worse", {**base_cfg, "decode": {"rank": "drop"}}, "variant"),
                         ("twin", {**base_cfg, "train": {"seed": 1}}, "variant")):
        record_methods(ws, [m], producer="test", kind="predictions", output=ws / f"{m}.parquet",
                       config=cfg, role=role)

    text = report_table(ReportTable.RESULTS, workspace=ws, fmt=ReportFormat.CSV, ci=True)
    rows = {r["Method"]: r for r in csv.DictReader(io.StringIO(text))}
    m = rows_by_key(res.metrics)
    want = m[("worse", "car", "mean", "AP_f", 1, None)]
    assert rows["worse"]["K=1 mAP_f"] == (f"{100 * want['value']:.1f} [{100 * want['ci_low']:.1f}"
                                          f", {100 * want['ci_high']:.1f}]")
    rows_csv_results_worse = rows["worse"]["K=1 mAP_f"]

    text = report_table(ReportTable.ABLATION, workspace=ws, fmt=ReportFormat.CSV, cls="car")
    rows = {r["Method"]: r for r in csv.DictReader(io.StringIO(text))}
    d = {(r["method"], r["versus"], r["k"]): r for r in res.differences.to_pylist()
         if r["class"] == "car" and r["metric"] == "AP_f" and r["subclass"] == "mean"}
    for k in (1, 5):
        dw = d[("worse", "base", k)]
        assert rows["worse"][f"95 % CI Δ K={k}"] == \
            f"[{100 * dw['ci_low']:.1f}, {100 * dw['ci_high']:.1f}]"
        assert rows["twin"][f"95 % CI Δ K={k}"] == "[0.0, 0.0]"
    marks = [f"K={k}" for k in (1, 5) if d[("worse", "base", k)]["ci_low"] > 0
             or d[("worse", "base", k)]["ci_high"] < 0]
    assert marks and rows["worse"]["Δ ≠ 0 at 95 %"] == ", ".join(marks)
    assert rows["twin"]["Δ ≠ 0 at 95 %"] == "" and rows["base"]["Δ ≠ 0 at 95 %"] == ""

    out = query_workspace(ws, "SELECT value, ci_low, ci_high FROM metric_differences WHERE "
                          "method = 'twin' AND versus = 'base' AND metric = 'AP_f' AND "
                          "subclass = 'all' AND k = 1 AND \"class\" = 'car'", OutputFormat.JSON)
    assert '"value": 0.0' in out and '"ci_low": 0.0' in out

    text = report_table(ReportTable.BREAKDOWN, workspace=ws, fmt=ReportFormat.CSV, ci=True)
    rows = {r["Method"]: r for r in csv.DictReader(io.StringIO(text))}
    ade = m[("base", "car", "all", "ADE", 1, None)]
    assert rows["base"]["ADE avg"] == (f"{ade['value']:.2f}" if ade["ci_low"] is None else
                                       f"{ade['value']:.2f} [{ade['ci_low']:.2f}, "
                                       f"{ade['ci_high']:.2f}]")
    assert rows["worse"]["mAP_f"] == rows_csv_results_worse
    code, err = fd(["report", "--table", "ablation", "--ci", "--workspace", ws], capsys)
    assert code == 2 and "--ci is for --table results or breakdown" in err
    plain = tmp_path / "plain"
    evaluate_workspace(ws, ws / "predictions", out=plain)
    code, err = fd(["report", "--table", "results", "--ci", "--eval", plain], capsys)
    assert code == 2 and "--bootstrap" in err and len(err.strip().splitlines()) == 1


def test_synth_val_fraction_makes_an_evaluation_world(tmp_path, capsys):
    """`fd synth --val-fraction`: the share of scenes in val (1 = evaluation only); bad → exit 2."""
    import json

    code, err = fd(["synth", "--scenes", 3, "--duration-s", 4, "--beams", 1, "--azimuth-steps", 8,
                    "--val-fraction", 0.5, "--out", tmp_path / "d"], capsys)
    assert code == 0, err
    splits = json.loads((tmp_path / "d" / "v1.0-synth" / "splits.json").read_text())
    assert len(splits["val"]) == 2 and len(splits["train"]) == 1
    code, err = fd(["synth", "--scenes", 3, "--val-fraction", 1.5, "--out", tmp_path / "e"],
                   capsys)
    assert code == 2 and "--val-fraction" in err and not (tmp_path / "e").exists()
