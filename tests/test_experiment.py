"""`fd experiment` on a tiny grid (toy world, --max-steps 2, a trained base and a decode-only
variant): the report's ablation table, the no-op rerun, an interrupted run completed on rerun,
the methods ⋈ metrics join of `fd query`, bad TOML as one line with nothing written, and every
shipped experiments/*.toml resolving."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import tiny

from fd.cli import main
from fd.experiment import parse_experiment, plan, resolve_experiment
from pipeline.errors import FdInputError
from reports.query import query_workspace

TOY = tiny.TOY
GRID = """
[experiment]
name = "tiny"
split = "train"
classes = ["car"]
tables = ["results", "ablation"]

[base]
name = "fdet"
model = "futuredet"
[base.set]
grid = { x_min_m = -12.8, x_max_m = 12.8, y_min_m = -12.8, y_max_m = 12.8, pillar_m = 0.8 }
model = { pfn_channels = [16], layer_nums = [1, 1], layer_strides = [1, 2], layer_channels = [16, 32], up_channels = [32, 32], out_stride = 1, head_channels = 32, head_conv_channels = 16 }
train = { num_workers = 0, validate = false, epochs = 1, batch_size = 1 }
data = { val_split = "train", nsweeps = 2 }

[variants.rank_first]
set = { "decode.rank" = "first" }
"""
# the base's settings of GRID as `key=value` overrides, for a detector trained outside the grid
DETECTOR_SMALL = ["x_min_m=-12.8", "x_max_m=12.8", "y_min_m=-12.8", "y_max_m=12.8",
                  "pillar_m=0.8", "pfn_channels=16", "layer_nums=1,1", "layer_strides=1,2",
                  "layer_channels=16,32", "up_channels=32,32", "out_stride=1",
                  "head_channels=32", "head_conv_channels=16", "num_workers=0",
                  "val_split=train", "validate=false", "batch_size=1", "epochs=1", "nsweeps=2"]


def run(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    return exc.value.code, capsys.readouterr().err


def mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob("*"))
            if p.is_file()}


def metrics(e: Path) -> list[dict]:
    return sorted(pq.read_table(e / "eval" / "metrics.parquet").to_pylist(),
                  key=lambda r: tuple(str(v) for v in r.values()))


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    ws, toml = tiny.experiment_world(root, GRID, "tiny.toml")
    e = root / "E"
    tiny.main_ok("experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2")
    return ws, toml, e


def test_grid_end_to_end_ablation_and_noop_rerun(grid, capsys):
    ws, toml, e = grid
    assert (e / "runs" / "fdet" / "checkpoints" / "last.pt").is_file()
    assert not (e / "runs" / "rank_first").exists()  # decode-only: trained nothing
    methods = {r["method"]: r for r in pq.read_table(e / "methods").to_pylist()}
    assert methods["rank_first"]["run"] == str(e / "runs" / "fdet")
    assert methods["rank_first"]["train_steps"] == methods["fdet"]["train_steps"] == 2
    assert (methods["fdet"]["role"], methods["rank_first"]["role"]) == ("base", "variant")
    csv = e.parent / "ablation.csv"
    code, err = run(["report", "--table", "ablation", "--workspace", e, "--format", "csv",
                     "--class", "car", "--out", csv], capsys)
    assert code == 0, err
    lines = csv.read_text().strip().splitlines()
    assert lines[0].split(",")[:2] == ["Method", "Changes"]
    assert "Δ K=1 mAP_f" in lines[0] and "Δ K=5 mAP_f" in lines[0] and \
        "K=5 non-linear AP_f" in lines[0]
    rows = [ln.split(",") for ln in lines[1:]]
    assert [(r[0], r[1]) for r in rows] == [("fdet", "(base)"), ("rank_first", "decode.rank=first")]
    assert rows[0][lines[0].split(",").index("Δ K=1 mAP_f")] == "0.0"
    report = (e / "report.md").read_text()
    assert "## ablation — car" in report and "Smoke run" in report
    before = mtimes(e)
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2"],
                    capsys)
    assert code == 0 and "nothing to do" in err
    assert mtimes(e) == before  # no file rewritten
    code, err = run(["experiment", "status", toml, "--out", e], capsys)
    assert code == 0


def test_query_joins_metrics_to_settings(grid):
    _, _, e = grid
    sql = ("SELECT s.value AS rank, m.method, m.value FROM metrics m JOIN method_settings s "
           "USING (method) WHERE s.key = 'decode.rank' AND m.metric = 'AP_f' AND "
           "m.subclass = 'mean' AND m.k = 1 AND m.threshold_m IS NULL AND m.\"class\" = 'car' "
           "ORDER BY m.method")
    out = query_workspace(e, sql, "csv").strip().splitlines()
    assert out[0] == "rank,method,value"
    assert [ln.split(",")[:2] for ln in out[1:]] == [["last", "fdet"], ["first", "rank_first"]]


def test_report_k_never_evaluated_is_one_line(grid, capsys):
    _, _, e = grid
    code, err = run(["report", "--table", "results", "--workspace", e, "--k", "3"], capsys)
    assert code == 2 and err.count("\n") == 1 and "K=3 was not evaluated" in err


def test_interrupted_run_completes_with_identical_metrics(grid, tmp_path, capsys):
    ws, toml, clean = grid
    e = tmp_path / "E"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-m", "fd.cli", "experiment", "run", str(toml),
                             "--data", str(ws), "--out", str(e), "--max-steps", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    marker = e / "state" / "infer-fdet.json"  # the first variant is done
    deadline = time.monotonic() + 600  # generous: the 2 cores are shared
    while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert marker.exists(), "the first variant did not finish"
    assert not (e / "report.md").exists(), "the run finished before the kill"
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2"],
                    capsys)
    assert code == 0, err
    assert "train →" not in err  # the base's run was done: not retrained
    assert metrics(e) == metrics(clean)


def test_runs_are_not_reused_past_max_steps_or_changed(grid, tmp_path, capsys):
    """A run trained past --max-steps is no smoke run; a changed training setting does not
    reuse the run trained with the old one; both refused with nothing written."""
    ws, toml, clean = grid
    e = tmp_path / "E"
    shutil.copytree(clean, e)
    before = mtimes(e)
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "1"],
                    capsys)
    assert code == 2 and "past --max-steps 1" in err
    changed = tmp_path / "changed.toml"
    changed.write_text(GRID.replace("out_stride = 1, head_channels = 32",
                                    "out_stride = 1, head_channels = 16"))
    code, err = run(["experiment", "run", changed, "--data", ws, "--out", e, "--max-steps", "2"],
                    capsys)
    assert code == 2 and "model.head_channels: 32 → 16" in err, err
    assert mtimes(e) == before


def _rerun_evaluation_only(grid, tmp_path, capsys, setting: str):
    """A copy of the clean grid rerun with one more [experiment] `setting`: it must redo the
    evaluation and the report only (no training, the runs and predictions untouched). Returns
    (E, stderr)."""
    ws, _, clean = grid
    e = tmp_path / "E"
    shutil.copytree(clean, e)
    toml = tmp_path / "changed.toml"
    toml.write_text(GRID.replace('name = "tiny"', f'name = "tiny"\n{setting}'))
    kept = {k: v for k, v in mtimes(e).items() if k.startswith(("runs/", "predictions/"))}
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2"],
                    capsys)
    assert code == 0, err
    assert "train →" not in err and "evaluate 2 variant(s)" in err, err
    assert {k: v for k, v in mtimes(e).items() if k in kept} == kept
    return e, err


def test_max_range_re_evaluates_only(grid, tmp_path, capsys):
    """experiment.max_range_m reaches fd evaluate; setting it redoes the evaluation and the
    report, never a training run or an inference."""
    _, _, clean = grid
    e, _ = _rerun_evaluation_only(grid, tmp_path, capsys, "max_range_m = 6")
    cfg = json.loads((e / "eval" / "evaluate.json").read_text())["config"]
    assert [c["range_m"] for c in cfg["classes"]] == [6.0]
    full = json.loads((clean / "eval" / "evaluate.json").read_text())["summary"]
    now = json.loads((e / "eval" / "evaluate.json").read_text())["summary"]
    assert now["ground_truth"]["car"]["positives"]["all"] < \
        full["ground_truth"]["car"]["positives"]["all"]


def test_bootstrap_key_re_evaluates_only_and_is_recorded(grid, tmp_path, capsys):
    """experiment.bootstrap (default 1000) reaches the evaluation and experiment.json; 0 turns
    the intervals off, redoing the evaluation and the report only."""
    _, _, clean = grid
    assert json.loads((clean / "experiment.json").read_text())["bootstrap"] == 1000
    e, err = _rerun_evaluation_only(grid, tmp_path, capsys, "bootstrap = 0")
    # the toy world is one segment: B = 1000 said "no intervals"; B = 0 does not try
    assert "no intervals" not in err
    assert json.loads((e / "experiment.json").read_text())["bootstrap"] == 0
    assert metrics(e) == metrics(clean)


BAD = {
    "bootstrap-negative": GRID.replace('name = "tiny"', 'name = "tiny"\nbootstrap = -1'),
    "bootstrap-too-large": GRID.replace('name = "tiny"', 'name = "tiny"\nbootstrap = 10001'),
    "bootstrap-one": GRID.replace('name = "tiny"', 'name = "tiny"\nbootstrap = 1'),
    "bootstrap-text": GRID.replace('name = "tiny"', 'name = "tiny"\nbootstrap = "1000"'),
    "bootstrap-float": GRID.replace('name = "tiny"', 'name = "tiny"\nbootstrap = 1000.0'),
    "max-range-zero": GRID.replace('name = "tiny"', 'name = "tiny"\nmax_range_m = 0'),
    "max-range-text": GRID.replace('name = "tiny"', 'name = "tiny"\nmax_range_m = "25"'),
    "unknown-key": GRID.replace('name = "tiny"', 'name = "tiny"\nepochs = 3'),
    "unknown-config-key": GRID + '\n[variants.x]\nset = { "decode.nope" = 1 }\n',
    "overrides-nothing": GRID + "\n[variants.same]\nset = {}\n",
    "same-value": GRID + '\n[variants.same]\nset = { "decode.rank" = "last" }\n',
    "duplicate": GRID + '\n[variants.rank_first]\nset = { "decode.rank" = "mean" }\n',
    "base-name-twice": GRID + '\n[variants.fdet]\nset = { "decode.rank" = "mean" }\n',
    "syntax": GRID + "\n[variants.x\n",
    "only-unknown": GRID,
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_toml_one_line_nothing_written(case, grid, tmp_path, capsys):
    ws = grid[0]
    toml = tmp_path / "bad.toml"
    toml.write_text(BAD[case])
    e = tmp_path / "E"
    extra = ["--only", "nope"] if case == "only-unknown" else []
    before = mtimes(ws)
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, *extra], capsys)
    assert code == 2 and err.startswith("fd: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    assert not e.exists() and mtimes(ws) == before


def test_parse_resolves_decode_only_and_retrain():
    text = GRID + ('\n[variants.seed1]\nset = { "train.seed" = 1 }\n'
                   '\n[variants.sweeps1]\nretrain = true\nset = { "data.nsweeps" = 1 }\n')
    v = {x.name: x for x in resolve_experiment(parse_experiment(text, "t.toml"))}
    assert (v["fdet"].run, v["rank_first"].run, v["seed1"].run, v["sweeps1"].run) == \
        ("fdet", "fdet", "seed1", "sweeps1")
    assert v["seed1"].role == "variant" and "decode.rank=first" in v["rank_first"].inference
    # the removed noise role: one line saying what to write instead (tests/test_experiment_seeds.py)
    with pytest.raises(FdInputError, match=r"noise is gone.*`seeds = \[0, 1\]` in \[base\]"):
        parse_experiment(text.replace('tables = ["results", "ablation"]',
                                      'tables = ["ablation"]\nnoise = "seed1"'), "t.toml")


def test_ablation_sql_deltas_changes_and_noise(tmp_path):
    """Hand-made metrics and settings: Δ in points against the base, the changed settings,
    (the paired intervals: tests/test_bootstrap.py; none here). Methods
    sharing fewer than half of the base's 4 keys (1 and 0 here) are other models: their
    Changes name the model (its `method` setting, else the producer) and the source."""
    import pyarrow as pa

    from pipeline.io import write_parquet_atomic
    from pipeline.methods import METHOD_SETTINGS, record_methods
    from pipeline.schemas import METRICS
    from reports.render import ReportFormat, ReportTable, report_table

    mean = {"base": (0.50, 0.60), "seed1": (0.52, 0.57), "v1": (0.51, 0.65),
            "v2": (0.40, 0.58), "nosettings": (0.9, 0.9), "fcst": (0.3, 0.4),
            "det+cv": (0.2, 0.2)}
    rows = [{"method": m, "class": "car", "subclass": sub, "metric": "AP_f", "k": k,
             "threshold_m": None, "final_threshold_m": None,
             "value": v[i] - (0.1 if sub == "static" else 0.0)}
            for m, v in mean.items() for i, k in enumerate((1, 5))
            for sub in ("static", "linear", "nonlinear", "mean")]
    write_parquet_atomic(pa.Table.from_pylist(rows, schema=METRICS),
                         tmp_path / "eval" / "metrics.parquet")
    base = {"decode": {"rank": "last"}, "model": {"warp_modes": 2}, "train": {"seed": 0},
            "extra": {"k": 1}}
    configs = {"base": base, "seed1": {**base, "train": {"seed": 1}},
               "v1": {**base, "decode": {"rank": "first"}},
               "v2": {"decode": {"rank": "last"}, "model": {"warp_modes": 0},
                      "train": {"seed": 0}}, "detections_only": base}
    roles = {"base": "base", "seed1": "noise"}
    for m, cfg in configs.items():
        record_methods(tmp_path, [m], producer="test", kind="predictions",
                       output=tmp_path / f"{m}.parquet", config=cfg, role=roles.get(m, "variant"))
    record_methods(tmp_path, ["fcst"], producer="experiment infer --tracks", kind="predictions",
                   output=tmp_path / "fcst.parquet", source_method="det+track",
                   config={"method": "trajectron", "train": {"seed": 0, "lr": 0.003}})
    record_methods(tmp_path, ["det+cv"], producer="experiment run-baselines",
                   kind="predictions", output=tmp_path / "det+cv.parquet", source_method="det",
                   config={"baselines": ["cv"], "split": "val"})
    assert pq.read_table(tmp_path / "method_settings" / "v2.parquet").schema == METHOD_SETTINGS
    text = report_table(ReportTable.ABLATION, workspace=tmp_path, fmt=ReportFormat.CSV,
                        cls="car")
    got = {r["Method"]: r for r in csv.DictReader(io.StringIO(text))}
    assert list(got) == ["base", "det+cv", "fcst", "seed1", "v1", "v2"]
    assert got["fcst"]["Changes"] == "model=trajectron, source=det+track"
    assert got["det+cv"]["Changes"] == "model=run-baselines, source=det"
    assert got["fcst"]["Δ K=1 mAP_f"] == "-20.0"
    got = {m: r for m, r in got.items() if m not in ("fcst", "det+cv")}
    assert got["base"]["Changes"] == "(base)" and got["seed1"]["Changes"] == "train.seed=1"
    assert got["v1"]["Changes"] == "decode.rank=first"
    assert got["v2"]["Changes"] == "extra.k=–, model.warp_modes=0"
    assert [got[m]["Δ K=1 mAP_f"] for m in got] == ["0.0", "2.0", "1.0", "-10.0"]
    assert [got[m]["Δ K=5 mAP_f"] for m in got] == ["0.0", "-3.0", "5.0", "-2.0"]
    # no metric_differences (an evaluation without --bootstrap): Δ without its interval
    assert [got[m]["Δ ≠ 0 at 95 %"] for m in got] == ["", "", "", ""]
    assert {got[m]["95 % CI Δ K=1"] for m in got} == {""}
    assert got["v2"]["K=1 static AP_f"] == "30.0" and got["v1"]["K=5 mAP_f"] == "65.0"


def test_detector_does_not_read_the_recurrence_keys(grid, tmp_path):
    """A detector trained with other values of `RECURRENCE_KEYS` is bit-identical, which is why
    `Family.training_settings` leaves them out for the detector (a base's `model.warp_modes` does
    not make a grid's detector stale) and keeps them for FutureDet."""
    import json

    import torch

    from fd.families import family
    from futuredet.config import RECURRENCE_KEYS, Method, apply_overrides, make_config
    from futuredet.train import train

    ws, _, _ = grid
    other = ["model.recurrent=false", "model.recurrent_channels=8", "model.recurrent_dilation=2",
             "model.step_kernel=1", "model.warp_modes=3", "model.warp_max_code=2",
             "model.warp_carry=mean"]
    assert sorted(k.split("=")[0] for k in other) == sorted(RECURRENCE_KEYS)
    runs = []
    for name, extra in (("a", []), ("b", other)):
        cfg = apply_overrides(make_config(Method.DETECTOR), DETECTOR_SMALL + extra)
        train(cfg, ws, tmp_path / name, max_steps=2, progress=False)
        runs.append(tmp_path / name)
    wa, wb = (torch.load(r / "checkpoints/last.pt", weights_only=True)["model"] for r in runs)
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)
    ca, cb = (json.loads((r / "config.json").read_text()) for r in runs)
    detector, futuredet = family("detector"), family("futuredet")
    assert detector.training_settings(ca) == detector.training_settings(cb)
    assert futuredet.training_settings(ca) != futuredet.training_settings(cb)


def test_grid_reuses_a_detector_run_whatever_its_recurrence_keys(grid, tmp_path, capsys):
    """A base with `model.warp_modes = 3` and a detector variant: a detector run trained with
    the default warp_modes (2) is the grid's detector, trained and inferred as it is."""
    import torch

    from futuredet.config import Method, apply_overrides, make_config
    from futuredet.train import train

    ws, _, _ = grid
    toml = tmp_path / "warp.toml"
    base = GRID.split("[variants.rank_first]")[0]
    assert "out_stride = 1," in base
    toml.write_text(base.replace("out_stride = 1,", "out_stride = 1, warp_modes = 3,")
                    + '[variants.det]\nmodel = "detector"\nbaselines = ["cv"]\n')
    e = tmp_path / "E"
    train(apply_overrides(make_config(Method.DETECTOR), DETECTOR_SMALL), ws, e / "runs" / "det",
          max_steps=2, progress=False)
    ckpt = e / "runs" / "det" / "checkpoints" / "last.pt"
    before = torch.load(ckpt, weights_only=True)
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--only", "det",
                     "--max-steps", "2"], capsys)
    assert code == 0, err
    after = torch.load(ckpt, weights_only=True)  # trained nothing
    assert after["position"] == before["position"]
    for k in before["model"]:
        torch.testing.assert_close(after["model"][k], before["model"][k], rtol=0, atol=0)
    assert (e / "detections" / "det.parquet").is_file()
    assert (e / "predictions" / "det-baselines.parquet").is_file()


@pytest.mark.parametrize("path", sorted((Path(__file__).parent.parent / "experiments").glob("*.toml")),
                         ids=lambda p: p.name)
def test_shipped_grids_parse_and_resolve(path):
    variants = resolve_experiment(parse_experiment(path.read_text(), str(path)))
    names = [v.name for v in variants]
    assert len(names) == len(set(names)) >= 2 and variants[0].role == "base"
    if "voxel-map" in names:  # the paper's + Map row on the voxel encoder: both keys, own run
        vm = {v.name: v for v in variants}["voxel-map"]
        assert vm.config["model"]["encoder"] == "voxel" and vm.config["model"]["map_channel"]
        assert vm.run == "voxel-map"


def test_plan_names_kinds_needs_and_done(grid, tmp_path):
    ws, toml, e = grid
    spec = parse_experiment(toml.read_text(), str(toml))
    stages = plan(spec, ws, e, max_steps=2)
    assert [(s.name, s.kind, s.family, s.variant, s.needs) for s in stages] == [
        ("train-fdet", "train", "futuredet", "fdet", ()),
        ("infer-fdet", "infer", "futuredet", "fdet", ("train-fdet",)),
        ("infer-rank_first", "infer", "futuredet", "rank_first", ("train-fdet",)),
        ("evaluate", "evaluate", None, None, ("infer-fdet", "infer-rank_first")),
        ("report", "report", None, None, ("evaluate",))]
    assert all(s.done for s in stages)
    assert stages[1].outputs == (e / "predictions" / "fdet.parquet",)
    # another --max-steps: the train key changes, and with it every key below
    assert not any(s.done for s in plan(spec, ws, e, max_steps=3))
    assert not any(s.done for s in plan(spec, ws, tmp_path / "empty", max_steps=2))
    assert [s.name for s in plan(spec, ws, e, only=["fdet"], max_steps=2)] == \
        ["train-fdet", "infer-fdet", "evaluate", "report"]


def test_stage_runs_exactly_one_stage_after_its_needs(grid, tmp_path, capsys):
    """--stage NAME: a stage whose needs are not done is one line with nothing written; a done
    stage is a no-op; otherwise it writes its outputs and its own state file only."""
    ws, toml, clean = grid
    e = tmp_path / "E"
    shutil.copytree(clean, e)
    (e / "state" / "infer-fdet.json").unlink()
    (e / "predictions" / "fdet.parquet").unlink()
    before = mtimes(e)
    argv = ["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2"]
    code, err = run([*argv, "--stage", "evaluate"], capsys)
    assert code == 2 and err == "fd: error: --stage evaluate: needs infer-fdet, which is not " \
        "done\n", err
    code, err = run([*argv, "--stage", "nope"], capsys)
    assert code == 2 and err.count("\n") == 1 and "no such stage" in err
    code, err = run([*argv, "--stage", "infer-rank_first"], capsys)
    assert code == 0 and "nothing to do: the stage is done" in err
    assert mtimes(e) == before
    code, err = run([*argv, "--stage", "infer-fdet"], capsys)
    assert code == 0, err
    changed = {k for k, v in mtimes(e).items() if before.get(k) != v}
    assert changed == {"predictions/fdet.parquet", "predictions/fdet.json",
                       "state/infer-fdet.json", "methods/fdet.parquet",
                       "method_settings/fdet.parquet"}
    assert (e / "predictions" / "fdet.parquet").read_bytes() == \
        (clean / "predictions" / "fdet.parquet").read_bytes()
    # the evaluation's input key is the same again: evaluate and report are done
    assert all(s.done for s in plan(parse_experiment(toml.read_text(), str(toml)), ws, e,
                                    max_steps=2))
    # a --stage run never writes E/experiment.json: one that is not this grid's is refused
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", tmp_path / "new",
                     "--max-steps", "2", "--stage", "train-fdet"], capsys)
    assert code == 2 and err.count("\n") == 1 and "is not this grid's" in err
    assert not (tmp_path / "new").exists()
