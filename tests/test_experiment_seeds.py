"""`fd experiment` seeds as data: `seeds = [0, 1]` trains one run per seed (`<group>@s<seed>`),
decode-only and tracking variants follow their source's seeds, the methods record seed and
group, the report shows mean ± sd over seeds; a grid without seeds keeps its stage keys;
bad seeds are one line, exit 2, nothing written."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
import tiny
from test_experiment import GRID, mtimes

from fd.experiment import parse_experiment, plan, resolve_experiment, select
from pipeline.errors import FdInputError

SEEDED = GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = [0, 1]', 1)
DETECTOR = ('\n[variants.det]\nmodel = "detector"\nbaselines = ["cv"]\n'
            '\n[variants.traj]\nmodel = "trajectron"\ntracks = "det"\nk = 2\n')


def resolved(text: str) -> dict:
    return {v.name: v for v in resolve_experiment(parse_experiment(text, "t.toml"))}


def test_seeds_expand_into_runs_named_by_seed():
    v = resolved(SEEDED)
    assert list(v) == ["fdet@s0", "fdet@s1", "rank_first@s0", "rank_first@s1"]
    assert [v[n].config["train"]["seed"] for n in v] == [0, 1, 0, 1]
    assert (v["fdet@s1"].run, v["rank_first@s1"].run) == ("fdet@s1", "fdet@s1")
    assert v["rank_first@s0"].needs == ("fdet@s0",) and not v["rank_first@s0"].trains
    assert v["rank_first@s1"].inference == v["rank_first@s0"].inference
    assert {(x.group_name, x.seed, x.seeded, x.role) for x in v.values()} == {
        ("fdet", 0, True, "base"), ("fdet", 1, True, "base"),
        ("rank_first", 0, True, "variant"), ("rank_first", 1, True, "variant")}
    assert v["fdet@s1"].group_of("fdet@s1") == "fdet"
    # one seed: today's name, that train.seed
    one = resolved(GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = [7]', 1))
    assert list(one) == ["fdet", "rank_first"] and one["rank_first"].run == "fdet"
    assert one["fdet"].config["train"]["seed"] == one["rank_first"].config["train"]["seed"] == 7
    assert not any(x.seeded for x in one.values())
    # no seeds anywhere: the variants exactly as before (no seed, no group)
    plain = resolved(GRID)
    assert [(x.name, x.group, x.seed) for x in plain.values()] == [("fdet", "", None),
                                                                  ("rank_first", "", None)]


def test_a_baselines_only_variant_of_a_seeded_detector_infers_with_each_seed():
    text = ('[base]\nname = "det"\nmodel = "detector"\nseeds = [0, 1]\nbaselines = ["cv"]\n'
            '[variants.multi]\nbaselines = ["cv-multi"]\n')
    v = resolved(text)
    assert [(x.name, x.run, x.needs, x.evaluated) for x in v.values()] == [
        ("det@s0", "det@s0", (), ("det@s0+cv",)), ("det@s1", "det@s1", (), ("det@s1+cv",)),
        ("multi@s0", "det@s0", ("det@s0",), ("multi@s0+cv-multi",)),
        ("multi@s1", "det@s1", ("det@s1",), ("multi@s1+cv-multi",))]
    assert v["multi@s1"].group_of("multi@s1+cv-multi") == "multi+cv-multi"
    assert v["multi@s1"].config["train"]["seed"] == 1
    with pytest.raises(FdInputError, match="multi trains nothing"):
        resolved(text + "seeds = [0, 1]\n")


def test_experiment_seeds_default_trained_groups_and_tracks_follow_the_detector(tmp_path):
    text = GRID.replace('name = "tiny"', 'name = "tiny"\nseeds = [3, 4]') + DETECTOR + \
        '\n[variants.sweeps1]\nretrain = true\nseeds = [5]\nset = { "data.nsweeps" = 1 }\n'
    v = resolved(text)
    assert [n for n in v if n.startswith(("fdet", "rank", "det", "traj", "sweeps"))] == [
        "fdet@s3", "fdet@s4", "rank_first@s3", "rank_first@s4", "det@s3", "det@s4",
        "traj@s3", "traj@s4", "sweeps1"]
    assert v["traj@s4"].spec.tracks == "det@s4" and v["traj@s4"].needs == ("det@s4",)
    assert v["traj@s4"].config["train"]["seed"] == 4 and v["sweeps1"].seed == 5
    assert v["det@s3"].evaluated == ("det@s3+cv",)
    assert v["det@s3"].group_of("det@s3+cv") == "det+cv"
    # the executors' stages: ordinary planned stages, one per seed
    names = [s.name for s in plan(parse_experiment(text, "t.toml"), tmp_path / "W",
                                         tmp_path / "E")]
    for n in ("train-fdet@s3", "train-fdet@s4", "infer-rank_first@s4", "train-det@s3",
              "baselines-det@s4", "track-det@s3", "train-traj@s4", "infer-traj@s3",
              "train-sweeps1", "evaluate", "report"):
        assert n in names, (n, names)
    assert not any(n.startswith("train-rank_first") for n in names)
    # --only a group: all its seeds and what they read
    assert [x.name for x in select(tuple(v.values()), ["traj"])] == [
        "det@s3", "det@s4", "traj@s3", "traj@s4"]


BAD = {
    "empty": (GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = []', 1),
              "non-empty list of integers"),
    "duplicate": (GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = [1, 2, 1]',
                               1), "seed 1 is given twice"),
    "float": (GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = [0, 1.5]', 1),
              "1.5 is not an integer seed"),
    "text": (GRID.replace('name = "tiny"', 'name = "tiny"\nseeds = "0,1"'),
             "experiment.seeds must be a non-empty list"),
    "bool": (GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = [true]', 1),
             "True is not an integer seed"),
    "negative": (GRID.replace('model = "futuredet"', 'model = "futuredet"\nseeds = [-1]', 1),
                 "-1 is not an integer seed"),
    "decode-only": (GRID.replace('set = { "decode.rank" = "first" }',
                                 'seeds = [0, 1]\nset = { "decode.rank" = "first" }'),
                    "rank_first trains nothing"),
    "tracks-other-seeds": (SEEDED.replace('name = "tiny"', 'name = "tiny"') + DETECTOR.replace(
        'baselines = ["cv"]', 'baselines = ["cv"]\nseeds = [0, 1]').replace(
        'k = 2', 'k = 2\nseeds = [0, 2]'), "differ from those of its tracks source det"),
    "noise": (GRID.replace('name = "tiny"', 'name = "tiny"\nnoise = "rank_first"'),
              "experiment.noise is gone"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_seeds_one_line_exit_2_nothing_written(case, tmp_path, capfd):
    text, message = BAD[case]
    with pytest.raises(FdInputError, match=message):
        resolve_experiment(parse_experiment(text, "t.toml"))
    toml = tmp_path / "bad.toml"
    toml.write_text(text)
    ws = tmp_path / "W"
    ws.mkdir()
    e = tmp_path / "E"
    r = tiny.run_main(capfd, "experiment", "run", toml, "--data", ws, "--out", e)
    assert r.returncode == 2 and r.stderr.startswith("fd: error: ") and \
        r.stderr.count("\n") == 1, r.stderr
    assert message in r.stderr and not e.exists() and not any(ws.iterdir())


# stage keys of GRID before seeds existed (commit c950498): a grid without seeds must keep
# them, so its finished stages stay done and its outputs are the same bytes
GOLDEN_KEYS_NOTE = ("recorded by c950498 (before seeds) running tests/test_experiment.py's GRID "
                    "with --max-steps 2 (its train record: 2 steps)")
GOLDEN_KEYS = {
    "train-fdet": "d22173e257a5ff0ef56cf18e44f3701ace6aac38006ae9aca9491d9446fe6068",
    "infer-fdet": "4f48ab482d60fe7ee5caa61716a5819f1d882d2752b21a7c1b50c9acce8e460d",
    "infer-rank_first": "bbf468b65b7b04e6b2164867a9c0e5ac12fb2fe702acec3f595c8e64a1fbd18a",
    "evaluate": "fc8ebd50c101b5e48df897c91f15c323119f0c49f5bc972dfb3f8ff9a4d19d6b",
    "report": "483c489bcb3441b05d16f7d6058daf887f6ac9d37c4a5adf44c309b9ff31973d",
}


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    root = tmp_path_factory.mktemp("seeds")
    ws, toml = tiny.experiment_world(root, SEEDED, "seeds.toml")
    e = root / "E"
    tiny.main_ok("experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2")
    return ws, toml, e


@pytest.mark.slow  # two 2-step trainings, four inferences, one evaluation (≈ 80 s loaded)
def test_seeded_grid_records_seeds_and_reports_mean_sd(seeded, capfd):
    ws, toml, e = seeded
    for s in (0, 1):
        assert (e / "runs" / f"fdet@s{s}" / "checkpoints" / "last.pt").is_file()
    assert not list((e / "runs").glob("rank_first*"))
    methods = {r["method"]: r for r in pq.read_table(e / "methods").to_pylist()}
    assert sorted(methods) == ["fdet@s0", "fdet@s1", "rank_first@s0", "rank_first@s1"]
    assert {m: (r["variant"], r["role"]) for m, r in methods.items()} == {
        "fdet@s0": ("fdet", "base"), "fdet@s1": ("fdet", "base"),
        "rank_first@s0": ("rank_first", "variant"), "rank_first@s1": ("rank_first", "variant")}
    assert methods["rank_first@s1"]["run"] == str(e / "runs" / "fdet@s1")
    settings = pq.read_table(e / "method_settings").to_pylist()
    got = {(r["method"], r["key"]): r["value"] for r in settings
           if r["key"] in ("experiment.group", "experiment.seed", "train.seed")}
    for m in methods:
        g, s = m.split("@s")
        assert got[(m, "experiment.group")] == g and got[(m, "experiment.seed")] == s
        assert got[(m, "train.seed")] == s
    rec = json.loads((e / "experiment.json").read_text())
    assert [(x["name"], x["group"], x["seed"]) for x in rec["variants"]] == [
        ("fdet@s0", "fdet", 0), ("fdet@s1", "fdet", 1), ("rank_first@s0", "rank_first", 0),
        ("rank_first@s1", "rank_first", 1)]
    # seed_metrics: the mean and sd over the two seeds of each metrics row
    m = {(r["method"], r["metric"], r["subclass"], r["k"], r["threshold_m"]): r["value"]
         for r in pq.read_table(e / "eval" / "metrics.parquet").to_pylist()
         if r["class"] == "car"}
    sm = [r for r in pq.read_table(e / "eval" / "seed_metrics.parquet").to_pylist()
          if r["class"] == "car" and r["metric"] == "AP_f" and r["threshold_m"] is None]
    assert {r["method"] for r in sm} == {"fdet", "rank_first"}
    for r in sm:
        a = m[(f"{r['method']}@s0", "AP_f", r["subclass"], r["k"], None)]
        b = m[(f"{r['method']}@s1", "AP_f", r["subclass"], r["k"], None)]
        assert r["seeds"] == 2 and r["value"] == pytest.approx((a + b) / 2, abs=1e-15)
        assert r["sd"] == pytest.approx(abs(a - b) / 2 ** 0.5, abs=1e-15)
    mean = next(r for r in sm if r["method"] == "fdet" and r["subclass"] == "linear"
                and r["k"] == 1)
    cell = f"{100 * mean['value']:.1f} ± {100 * mean['sd']:.1f}"
    report = (e / "report.md").read_text()
    assert "Seeds: `fdet` 0, 1; `rank_first` 0, 1." in report
    row = next(ln for ln in report.splitlines() if ln.startswith("| fdet |"))
    assert row.split(" | ")[4] == cell, (row, cell)
    assert "| rank_first | decode.rank=first |" in report
    # queryable: fd query over the seed tables; fd report --seeds
    r = tiny.run_main(capfd, "query", "-w", e, "--format", "csv",
                      "SELECT method, seeds FROM seed_metrics WHERE metric = 'AP_f' AND "
                      "subclass = 'mean' AND k = 1 AND threshold_m IS NULL ORDER BY method")
    assert r.returncode == 0 and r.stdout == "method,seeds\nfdet,2\nrank_first,2\n"
    r = tiny.run_main(capfd, "report", "--table", "ablation", "--seeds", "--workspace", e,
                      "--format", "csv")
    assert r.returncode == 0 and r.stdout.splitlines()[1].startswith("fdet,(base),"), r.stdout
    import csv
    import io
    abl = {row["Method"]: row for row in csv.DictReader(io.StringIO(r.stdout))}
    sd1 = next(x["sd"] for x in pq.read_table(e / "eval" / "seed_metrics.parquet").to_pylist()
               if (x["method"], x["class"], x["metric"], x["subclass"], x["k"],
                   x["threshold_m"]) == ("fdet", "car", "AP_f", "mean", 1, None))
    assert abl["fdet"]["sd K=1 mAP_f"] == f"{100 * sd1:.1f}"
    r = tiny.run_main(capfd, "report", "--table", "breakdown", "--seeds", "--workspace", e)
    assert r.returncode == 2 and "--seeds is for --table results or ablation" in r.stderr
    # a complete seeded grid reruns without writing a file
    before = mtimes(e)
    r = tiny.run_main(capfd, "experiment", "run", toml, "--data", ws, "--out", e,
                      "--max-steps", "2")
    assert r.returncode == 0 and "nothing to do" in r.stderr and mtimes(e) == before


def test_report_seeds_needs_the_seed_tables(tmp_path, capfd):
    (tmp_path / "W" / "eval").mkdir(parents=True)
    import pyarrow as pa

    from pipeline.schemas import METRICS
    pq.write_table(pa.Table.from_pylist([], schema=METRICS),
                   tmp_path / "W" / "eval" / "metrics.parquet")
    r = tiny.run_main(capfd, "report", "--table", "results", "--seeds", "--workspace",
                      tmp_path / "W")
    assert r.returncode == 2 and "no seed_metrics table" in r.stderr


def test_a_grid_without_seeds_keeps_its_stage_keys(tmp_path):
    """GRID's stage records as the code before seeds wrote them (GOLDEN_KEYS, with the
    outputs present): the plan finds every stage done, so nothing reruns and every output
    keeps its bytes."""
    spec = parse_experiment(GRID, "tiny.toml")
    e = tmp_path / "E"
    outputs = {"train-fdet": "runs/fdet/checkpoints/last.pt",
               "infer-fdet": "predictions/fdet.parquet",
               "infer-rank_first": "predictions/rank_first.parquet",
               "evaluate": "eval/metrics.parquet", "report": "report.md"}
    for name, key in GOLDEN_KEYS.items():
        (e / outputs[name]).parent.mkdir(parents=True, exist_ok=True)
        (e / outputs[name]).touch()
        rec = {"key": key, "config": {}} | ({"steps": 2} if name == "train-fdet" else {})
        (e / "state").mkdir(exist_ok=True)
        (e / "state" / f"{name}.json").write_text(json.dumps(rec))
    stages = plan(spec, tmp_path / "W", e, max_steps=2)
    assert [(s.name, s.done) for s in stages] == [(n, True) for n in GOLDEN_KEYS], \
        GOLDEN_KEYS_NOTE
    assert [s.outputs[0] for s in stages] == [e / p for p in outputs.values()]
