"""Hostile input and faults (issue 16): every command, bad input in-process through
`fd.cli.main` (as the console script runs it), faults in a subprocess where the process is the
point (kill -9, Ctrl-C, a full or read-only file system seen by a fresh process).

Bad input: exit 2, stderr exactly one line `fd: error: …`, no traceback, nothing written or
changed (every file and folder under the test's folder, the workspace copy included, hashed
before and after). Faults: read-only and full output locations (tmpfs mounts; where mounting is
not allowed they skip, listed loudly in the summary), corrupt Parquet / checkpoint / config, a
truncated scene, Ctrl-C, kill -9 at several points of prepare / evaluate / train and inside
infer's write, each followed by a rerun equal to a clean run.

Inputs are built once per module: a 3-scene × 6 s simulated world (8 beams) prepared with 2
sweeps, its simulated detections, baselines and evaluation; the toy world of toyworld.py and a
run trained on it for 4 steps. Tests copy what they write into; the shared ones are never written.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pyarrow.parquet as pq
import pytest
import tiny
from toyworld import make_toy_workspace

FD = [sys.executable, "-m", "fd.cli"]
PROGRESS = re.compile(r"\d+%\|")  # a tqdm bar drawn before the error: not a message line
SYNTH = ["--scenes", "3", "--duration-s", "6", "--beams", "8", "--azimuth-steps", "250"]
TABLES = ("samples", "sweeps", "gt_tracks", "gt_boxes")
TOY = tiny.TOY
# the shared toy world is read, never written: no point cache in it
SMALL = tiny.overrides("num_workers=0", "val_split=train", "validate=false", tiny.NO_CACHE)
SETS = tiny.sets(SMALL)


def fd(*args, timeout: float = 120, check: bool = False) -> subprocess.CompletedProcess:
    proc = subprocess.run([*FD, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, check=False)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def start(*args) -> subprocess.Popen:
    return subprocess.Popen([*FD, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def snapshot(*roots: Path) -> dict[str, str]:
    """relative path → sha256 of every file, "dir" for every folder, under each root."""
    out = {}
    for root in roots:
        root = Path(root)
        if not root.exists():
            continue
        for dirpath, dirnames, filenames in os.walk(root):
            for d in dirnames:
                out[os.path.relpath(os.path.join(dirpath, d), root.parent)] = "dir"
            for f in filenames:
                p = os.path.join(dirpath, f)
                with open(p, "rb") as fh:
                    out[os.path.relpath(p, root.parent)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def assert_one_line_error(proc, code: int | tuple = 2) -> None:
    text = proc.stdout + proc.stderr
    codes = code if isinstance(code, tuple) else (code,)
    assert proc.returncode in codes, f"exit {proc.returncode}\n{text[-3000:]}"
    assert "Traceback" not in text, text[-3000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not PROGRESS.search(ln)]
    assert len(lines) == 1 and lines[0].startswith("fd: error: "), proc.stderr[-3000:]


@pytest.fixture
def cli(capfd):
    """cli(*args, check=False): `fd ARGS` in-process (tiny.run_main); check: exit 0."""
    def run(*args, check: bool = False) -> subprocess.CompletedProcess:
        proc = tiny.run_main(capfd, *args)
        if check:
            assert proc.returncode == 0, proc.stderr[-3000:]
        return proc
    return run


def temp_leftovers(root: Path) -> list[str]:
    return sorted(str(p) for p in Path(root).rglob("*")
                  if p.name.endswith(".tmp") or p.name.startswith(".tmp"))


def wait_then_kill(proc: subprocess.Popen, until, timeout: float = 60) -> bool:
    """SIGKILL `proc` once `until()` is true (or timeout); False if it had already ended."""
    t0 = time.monotonic()
    while not until() and time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            return False
        time.sleep(0.01)
    ended = proc.poll() is not None
    proc.kill()
    proc.communicate()
    return not ended


def after(seconds: float):
    t0 = time.monotonic()
    return lambda: time.monotonic() - t0 >= seconds


def appears(pattern_root: Path, pattern: str):
    return lambda: any(Path(pattern_root).glob(pattern))


# ---------------------------------------------------------------------------------------------
# module inputs


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SimpleNamespace:
    root = tmp_path_factory.mktemp("hostile_world")
    ds, ws = root / "ds", root / "ws"
    tiny.main_ok("synth", "--out", ds, *SYNTH, "--workers", "2")
    tiny.main_ok("prepare", "--dataroot", ds, "--version", "v1.0-synth", "--out", ws,
                 "--nsweeps", "2")
    tables = root / "tables"  # the clean prepare, before anything else is written
    shutil.copytree(ws, tables)
    tiny.main_ok("detect", "--simulated", "--data", ws, "--split", "val")
    tiny.main_ok("run-baselines", "--data", ws, "--detections", "simdet", "--split", "val")
    tiny.main_ok("evaluate", "--data", ws, "--predictions",
                 ws / "predictions" / "simdet-baselines.parquet", "--out", ws / "eval")
    samples = pq.read_table(ws / "samples").to_pylist()
    return SimpleNamespace(ds=ds, ws=ws, tables=tables, samples=samples,
                           val=[s["sample_token"] for s in samples if s["split"] == "val"])


# `toy`: the session's shared toy workspace (conftest.py), read only


@pytest.fixture(scope="module")
def trained(toy, tmp_path_factory) -> SimpleNamespace:
    """A detector run of 4 steps (2 epochs of 2) and its detections on the toy world."""
    root = tmp_path_factory.mktemp("hostile_run")
    run = root / "run"
    tiny.main_ok("train", "--data", toy, "--out", run, "--max-steps", "4", *SETS)
    det = root / "det.parquet"
    tiny.main_ok("infer", "--run", run, "--data", toy, "--split", "train", "--out", det)
    return SimpleNamespace(run=run, det=det)


class Ctx:
    """Paths of one case under tmp_path: copies of the shared inputs made on first use."""

    def __init__(self, tmp: Path, world, request):
        self.tmp, self._world, self._request = tmp, world, request
        self.out = tmp / "out"
        (tmp / "in").mkdir()
        self.inp = tmp / "in"

    def _copy(self, src: Path, name: str) -> Path:
        dst = self.tmp / name
        if not dst.exists():
            shutil.copytree(src, dst)
        return dst

    @property
    def ws(self) -> Path:
        return self._copy(self._world.ws, "ws")

    @property
    def ds(self) -> Path:
        return self._world.ds  # read by prepare only, never written

    @property
    def toy(self) -> Path:
        return self._copy(self._request.getfixturevalue("toy"), "toy")

    @property
    def run(self) -> Path:
        return self._copy(self._request.getfixturevalue("trained").run, "run")

    def preds(self) -> Path:
        return self.ws / "predictions" / "simdet-baselines.parquet"


def nuscenes_doc(tokens, **override) -> dict:
    box = {"translation": [1.0, 2.0, 0.5], "size": [1.9, 4.5, 1.6], "rotation": [1, 0, 0, 0],
           "velocity": [0.0, 0.0], "detection_name": "car", "detection_score": 0.5,
           "attribute_name": ""}
    box.update(override)
    box = {k: v for k, v in box.items() if v is not None}
    return {"meta": {"use_lidar": True}, "results": {t: [dict(box)] for t in tokens}}


def write_json(path: Path, doc) -> Path:
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def nan_detections(c: Ctx) -> Path:
    import pyarrow as pa

    t = pq.read_table(c.ws / "detections" / "simdet.parquet")
    x = t.column("x_m").to_pylist()
    x[0] = float("nan")
    t = t.set_column(t.schema.get_field_index("x_m"), "x_m", pa.array(x, pa.float64()))
    p = c.inp / "nan.parquet"
    pq.write_table(t, p)
    return p


def garbage(path: Path) -> Path:
    path.write_bytes(b"PAR1" + os.urandom(3000) + b"PAR1")
    return path


# Each case: id → function of Ctx returning the argument list (it may write inputs under c.inp).
BAD = {
    # synth
    "synth-scenes-0": lambda c: ["synth", "--out", c.out, *SYNTH[2:], "--scenes", "0"],
    "synth-scenes-negative": lambda c: ["synth", "--out", c.out, "--scenes", "-1"],
    "synth-scenes-enormous": lambda c: ["synth", "--out", c.out, "--scenes", str(10 ** 30)],
    "synth-duration-0": lambda c: ["synth", "--out", c.out, "--scenes", "1", "--duration-s", "0"],
    "synth-duration-nan": lambda c: ["synth", "--out", c.out, "--scenes", "1",
                                     "--duration-s", "nan"],
    "synth-workers-0": lambda c: ["synth", "--out", c.out, *SYNTH, "--workers", "0"],
    "synth-beams-0": lambda c: ["synth", "--out", c.out, *SYNTH[:4], "--beams", "0"],
    "synth-azimuth-0": lambda c: ["synth", "--out", c.out, *SYNTH[:6], "--azimuth-steps", "0"],
    "synth-motion-mix": lambda c: ["synth", "--out", c.out, "--motion-mix", "chaos"],
    "synth-preview-not-png": lambda c: ["synth", "--preview", c.out / "p.txt", *SYNTH],
    "synth-out-under-file": lambda c: ["synth", "--out", write_json(c.inp / "f", "x") / "d",
                                       *SYNTH],
    "synth-unknown-option": lambda c: ["synth", "--out", c.out, "--scene", "3"],
    # prepare
    "prepare-no-dataroot": lambda c: ["prepare", "--dataroot", c.inp / "nope", "--version",
                                      "v1.0-synth", "--out", c.out],
    "prepare-version": lambda c: ["prepare", "--dataroot", c.ds, "--version", "v9.9",
                                  "--out", c.out],
    "prepare-split": lambda c: ["prepare", "--dataroot", c.ds, "--version", "v1.0-synth",
                                "--out", c.out, "--split", "nosuch"],
    "prepare-scene": lambda c: ["prepare", "--dataroot", c.ds, "--version", "v1.0-synth",
                                "--out", c.out, "--scenes", "synth-9999"],
    "prepare-nsweeps-0": lambda c: ["prepare", "--dataroot", c.ds, "--version", "v1.0-synth",
                                    "--out", c.out, "--nsweeps", "0"],
    "prepare-workers-0": lambda c: ["prepare", "--dataroot", c.ds, "--version", "v1.0-synth",
                                    "--out", c.out, "--workers", "0"],
    "prepare-class": lambda c: ["prepare", "--dataroot", c.ds, "--version", "v1.0-synth",
                                "--out", c.out, "--classes", "car,spaceship"],
    "prepare-mixed-settings": lambda c: ["prepare", "--dataroot", c.ds, "--version",
                                         "v1.0-synth", "--out", c.ws, "--nsweeps", "3"],
    "prepare-out-in-table-folder": lambda c: ["prepare", "--dataroot", c.ds, "--version",
                                              "v1.0-synth", "--out", c.ws / "samples",
                                              "--nsweeps", "2"],
    # detect
    "detect-not-simulated": lambda c: ["detect", "--data", c.ws],
    "detect-method-traversal": lambda c: ["detect", "--simulated", "--data", c.ws,
                                          "--method", "../../x"],
    "detect-method-empty": lambda c: ["detect", "--simulated", "--data", c.ws, "--method", ""],
    "detect-split": lambda c: ["detect", "--simulated", "--data", c.ws, "--split", "nosuch"],
    "detect-no-workspace": lambda c: ["detect", "--simulated", "--data", c.inp / "nope"],
    "detect-seed-negative": lambda c: ["detect", "--simulated", "--data", c.ws, "--seed", "-1"],
    "detect-out-in-table-folder": lambda c: ["detect", "--simulated", "--data", c.ws,
                                             "--out", c.ws / "samples" / "x.parquet"],
    # run-baselines
    "baselines-no-detections": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                          "nosuch"],
    "baselines-method": lambda c: ["run-baselines", "--data", c.ws, "--detections", "simdet",
                                   "--methods", "cp,teleport"],
    "baselines-methods-empty": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                          "simdet", "--methods", ","],
    "baselines-fallback-0": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                       "simdet", "--fallback-dt-s", "0"],
    "baselines-fallback-nan": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                         "simdet", "--fallback-dt-s", "nan"],
    "baselines-iou-above-1": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                        "simdet", "--static-min-iou", "2"],
    "baselines-nan-detections": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                           nan_detections(c), "--out", c.out / "p.parquet"],
    "baselines-split": lambda c: ["run-baselines", "--data", c.ws, "--detections", "simdet",
                                  "--split", "nosuch"],
    "baselines-out-in-table-folder": lambda c: ["run-baselines", "--data", c.ws, "--detections",
                                                "simdet", "--out",
                                                c.ws / "gt_tracks" / "p.parquet"],
    # import
    "import-missing-file": lambda c: ["import", c.inp / "nope.json", "--format", "nuscenes-json",
                                      "--method", "m", "--data", c.ws],
    "import-malformed-json": lambda c: ["import", write_json(c.inp / "a.json", "{\"results\":"),
                                        "--format", "nuscenes-json", "--method", "m",
                                        "--data", c.ws],
    "import-deep-json": lambda c: ["import", write_json(c.inp / "a.json", "[" * 100_000
                                                        + "]" * 100_000),
                                   "--format", "nuscenes-json", "--method", "m", "--data", c.ws],
    "import-nan-translation": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        [s["sample_token"] for s in c._world.samples], translation=[float("nan"), 0, 0])),
        "--format", "nuscenes-json", "--method", "m", "--data", c.ws],
    "import-inf-translation": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        [s["sample_token"] for s in c._world.samples], translation=[1.0, float("inf"), 0])),
        "--format", "nuscenes-json", "--method", "m", "--data", c.ws],
    "import-missing-score": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        [s["sample_token"] for s in c._world.samples], detection_score=None)),
        "--format", "nuscenes-json", "--method", "m", "--data", c.ws],
    "import-zero-quaternion": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        [s["sample_token"] for s in c._world.samples], rotation=[0, 0, 0, 0])),
        "--format", "nuscenes-json", "--method", "m", "--data", c.ws],
    "import-unknown-token": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        ["0" * 32])), "--format", "nuscenes-json", "--method", "m", "--data", c.ws],
    "import-method-traversal": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        c._world.val)), "--format", "nuscenes-json", "--method", "../x", "--data", c.ws],
    "import-format": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        c._world.val)), "--format", "kitti", "--method", "m", "--data", c.ws],
    "import-futuredet-malformed": lambda c: ["import", write_json(c.inp / "a.json",
                                                                  {"results": []}),
                                             "--format", "futuredet-json", "--method", "m",
                                             "--data", c.ws],
    "import-out-in-table-folder": lambda c: ["import", write_json(c.inp / "a.json", nuscenes_doc(
        c._world.val)), "--format", "nuscenes-json", "--method", "m", "--data", c.ws,
        "--out", c.ws / "samples" / "m.parquet"],
    # export
    "export-no-predictions": lambda c: ["export", "--data", c.ws, "--predictions",
                                        c.inp / "nope.parquet", "--out", c.out / "x.json"],
    "export-split": lambda c: ["export", "--data", c.ws, "--predictions", c.preds(),
                               "--split", "nosuch", "--out", c.out / "x.json"],
    "export-method": lambda c: ["export", "--data", c.ws, "--predictions", c.preds(),
                                "--method", "nosuch", "--out", c.out / "x.json"],
    "export-corrupt-predictions": lambda c: ["export", "--data", c.ws, "--predictions",
                                             garbage(c.inp / "p.parquet"),
                                             "--out", c.out / "x.json"],
    "export-out-in-table-folder": lambda c: ["export", "--data", c.ws, "--predictions",
                                             c.preds(), "--out", c.ws / "samples" / "x.json"],
    # evaluate
    "evaluate-k-0": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                               "--k", "0", "--out", c.out],
    "evaluate-k-huge": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                                  "--k", "20000", "--out", c.out],
    "evaluate-k-text": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                                  "--k", "1,five", "--out", c.out],
    "evaluate-class": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                                 "--classes", "car,spaceship", "--out", c.out],
    "evaluate-profile": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                                   "--profile", "lenient", "--out", c.out],
    "evaluate-horizon-7": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                                     "--horizon-steps", "7", "--out", c.out],
    "evaluate-horizon-negative": lambda c: ["evaluate", "--data", c.ws, "--predictions",
                                            c.preds(), "--horizon-steps", "-1", "--out", c.out],
    "evaluate-split-subset": lambda c: ["evaluate", "--data", c.ws, "--predictions", c.preds(),
                                        "--split", "train", "--out", c.out],
    "evaluate-out-in-table-folder": lambda c: ["evaluate", "--data", c.ws, "--predictions",
                                               c.preds(), "--out", c.ws / "samples"],
    "evaluate-no-predictions": lambda c: ["evaluate", "--data", c.ws, "--predictions",
                                          c.inp / "nope.parquet", "--out", c.out],
    "evaluate-nan-predictions": lambda c: ["evaluate", "--data", c.ws, "--predictions",
                                           nan_detections(c), "--horizon-steps", "0",
                                           "--out", c.out],
    "evaluate-corrupt-predictions": lambda c: ["evaluate", "--data", c.ws, "--predictions",
                                               garbage(c.inp / "p.parquet"), "--out", c.out],
    # report
    "report-neither": lambda c: ["report", "--workspace", c.ws],
    "report-both": lambda c: ["report", "--workspace", c.ws, "--table", "results",
                              "--plot", "pr"],
    "report-no-eval": lambda c: ["report", "--table", "results", "--eval", c.inp / "nope"],
    "report-k-0": lambda c: ["report", "--table", "results", "--workspace", c.ws,
                             "--k", "0", "--out", c.out / "r.md"],
    "report-class": lambda c: ["report", "--table", "breakdown", "--workspace", c.ws,
                               "--class", "spaceship", "--out", c.out / "r.md"],
    "report-format": lambda c: ["report", "--table", "results", "--workspace", c.ws,
                                "--format", "docx"],
    "report-bev-no-sample": lambda c: ["report", "--plot", "bev", "--workspace", c.ws],
    "report-bev-unknown-sample": lambda c: ["report", "--plot", "bev", "--workspace", c.ws,
                                            "--sample", "nosuch", "--out", c.out / "b.png"],
    "report-out-in-table-folder": lambda c: ["report", "--table", "results", "--workspace",
                                             c.ws, "--out", c.ws / "samples" / "r.md"],
    "report-corrupt-metrics": lambda c: ["report", "--table", "results", "--workspace",
                                         (garbage(c.ws / "eval" / "metrics.parquet"), c.ws)[1],
                                         "--out", c.out / "r.md"],
    # query
    "query-delete": lambda c: ["query", "-w", c.ws, "DELETE FROM samples"],
    "query-two-statements": lambda c: ["query", "-w", c.ws, "SELECT 1; SELECT 2"],
    "query-read-outside": lambda c: ["query", "-w", c.ws,
                                     "SELECT * FROM read_csv_auto('/etc/passwd')"],
    "query-copy-to": lambda c: ["query", "-w", c.ws,
                                f"COPY (SELECT 1) TO '{c.out / 'x.csv'}'"],
    "query-attach": lambda c: ["query", "-w", c.ws, f"ATTACH '{c.out / 'x.db'}'"],
    "query-syntax": lambda c: ["query", "-w", c.ws, "SELEC 1"],
    "query-unknown-table": lambda c: ["query", "-w", c.ws, "SELECT * FROM nosuch"],
    "query-no-workspace": lambda c: ["query", "-w", c.inp / "nope", "SELECT 1"],
    "query-corrupt-touched": lambda c: ["query", "-w", (garbage(
        c.ws / "predictions" / "bad.parquet"), c.ws)[1], "SELECT count(*) FROM predictions"],
    # demo
    "demo-scenes-0": lambda c: ["demo", "--out", c.out, "--scenes", "0"],
    "demo-duration-negative": lambda c: ["demo", "--out", c.out, "--duration-s", "-1"],
    "demo-workers-0": lambda c: ["demo", "--out", c.out, "--scenes", "1", "--workers", "0"],
    "demo-out-under-file": lambda c: ["demo", "--out", write_json(c.inp / "f", "x") / "ws"],
    # train (torch: each costs a few seconds)
    "train-epochs-0": lambda c: ["train", "--data", c.toy, "--out", c.out, "--epochs", "0", *SETS],
    "train-epochs-negative": lambda c: ["train", "--data", c.toy, "--out", c.out,
                                        "--epochs", "-1", *SETS],
    "train-max-steps-negative": lambda c: ["train", "--data", c.toy, "--out", c.out,
                                           "--max-steps", "-5", *SETS],
    "train-device-tpu": lambda c: ["train", "--data", c.toy, "--out", c.out, "--device", "tpu",
                                   "--max-steps", "1", *SETS],
    "train-batch-size-0": lambda c: ["train", "--data", c.toy, "--out", c.out, "--max-steps",
                                     "1", *SETS, "--set", "batch_size=0"],
    "train-epochs-enormous": lambda c: ["train", "--data", c.toy, "--out", c.out, "--epochs",
                                        str(10 ** 30), *SETS],
    "train-corrupt-checkpoint": lambda c: ["train", "--data", c.toy, "--out", (garbage(
        c.run / "checkpoints" / "last.pt"), c.run)[1], "--resume"],
    # infer
    "infer-batch-size-0": lambda c: ["infer", "--run", c.run, "--data", c.toy, "--split",
                                     "train", "--batch-size", "0", "--out", c.out / "d.parquet"],
    "infer-device-tpu": lambda c: ["infer", "--run", c.run, "--data", c.toy, "--split", "train",
                                   "--device", "tpu", "--out", c.out / "d.parquet"],
    "infer-method-traversal": lambda c: ["infer", "--run", c.run, "--data", c.toy, "--split",
                                         "train", "--method", "../x"],
    "infer-corrupt-checkpoint": lambda c: ["infer", "--run", (garbage(
        c.run / "checkpoints" / "last.pt"), c.run)[1], "--data", c.toy, "--split", "train",
        "--out", c.out / "d.parquet"],
    "infer-corrupt-config": lambda c: ["infer", "--run", (write_json(
        c.run / "config.json", "{\"method\": "), c.run)[1], "--data", c.toy, "--split", "train",
        "--out", c.out / "d.parquet"],
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_one_line_nothing_written(case, world, tmp_path, request, capfd):
    c = Ctx(tmp_path, world, request)
    args = BAD[case](c)
    before = snapshot(tmp_path)
    proc = tiny.run_main(capfd, *args)
    assert_one_line_error(proc)
    after_ = snapshot(tmp_path)
    changed = sorted(k for k in before.keys() | after_.keys() if before.get(k) != after_.get(k))
    assert not changed, f"{case} changed {changed[:10]}"


# ---------------------------------------------------------------------------------------------
# faults: corrupt or truncated files, read-only and full output locations


def test_corrupt_parquet_untouched_by_query_and_report(world, tmp_path, cli):
    """A corrupt file in predictions/ does not break a query or a report that never reads it."""
    ws = shutil.copytree(world.ws, tmp_path / "ws")
    garbage(ws / "predictions" / "bad.parquet")
    before = snapshot(ws)
    q = cli("query", "-w", ws, "SELECT count(*) AS n FROM samples", "--format", "csv")
    assert q.returncode == 0, q.stderr
    assert q.stdout.split() == ["n", str(len(world.samples))]
    r = cli("report", "--table", "results", "--workspace", ws)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert snapshot(ws) == before


@pytest.mark.slow
def test_truncated_scene_is_rebuilt_on_rerun(world, tmp_path, cli):
    ws = shutil.copytree(world.tables, tmp_path / "ws")
    victim = min((ws / "samples").glob("*.parquet"))
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    proc = cli("prepare", "--dataroot", world.ds, "--version", "v1.0-synth", "--out", ws,
              "--nsweeps", "2")
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert_same_prepare(ws, world.tables)


@pytest.fixture
def mount(tmp_path):
    """mount(name, size, ro=False) → a fresh tmpfs under tmp_path; unmounted afterwards."""
    mounted = []

    def make(name: str, size: str, ro: bool = False) -> Path:
        p = tmp_path / name
        p.mkdir()
        opts = f"size={size}" + (",ro" if ro else "")
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(p)],
                           capture_output=True, text=True, check=False)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
        mounted.append(p)
        return p

    yield make
    for p in reversed(mounted):
        subprocess.run(["umount", str(p)], capture_output=True, check=False)


def fill(folder: Path) -> None:
    """Fill the file system of `folder` to the last byte."""
    fdesc = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        for chunk in (1 << 16, 4096, 1):
            try:
                while True:
                    os.write(fdesc, b"\0" * chunk)
            except OSError:
                pass
    finally:
        os.close(fdesc)


FAULT_OUT = {
    "export": lambda w, o: ["export", "--data", w, "--predictions",
                            w / "predictions" / "simdet-baselines.parquet", "--out", o / "x.json"],
    "report": lambda w, o: ["report", "--table", "results", "--workspace", w, "--out",
                            o / "r.md"],
    "import": lambda w, o: ["import", w / "sub.json", "--format", "nuscenes-json", "--method",
                            "m", "--data", w, "--out", o / "m.parquet"],
    "detect": lambda w, o: ["detect", "--simulated", "--data", w, "--split", "val",
                            "--out", o / "d.parquet"],
    "run-baselines": lambda w, o: ["run-baselines", "--data", w, "--detections", "simdet",
                                   "--out", o / "p.parquet"],
    "prepare": lambda w, o: ["prepare", "--dataroot", w.parent / "ds", "--version",
                             "v1.0-synth", "--out", o / "ws", "--nsweeps", "2"],
    "evaluate": lambda w, o: ["evaluate", "--data", w, "--predictions",
                              w / "predictions" / "simdet-baselines.parquet", "--out", o / "e"],
}


def _fault_ws(world, tmp_path) -> Path:
    ws = shutil.copytree(world.ws, tmp_path / "ws")
    write_json(ws / "sub.json", nuscenes_doc(world.val))
    (tmp_path / "ds").symlink_to(world.ds)
    return ws


@pytest.mark.parametrize("command", list(FAULT_OUT))
def test_read_only_output_location(command, world, tmp_path, mount, cli):
    ro = mount("ro", "1m", ro=True)
    ws = _fault_ws(world, tmp_path)
    before = snapshot(ws)
    proc = cli(*FAULT_OUT[command](ws, ro))
    assert_one_line_error(proc, (1, 2))  # 2: refused up front; 1: an OSError while writing
    assert snapshot(ws) == before and not any(ro.iterdir())


@pytest.mark.parametrize("command", ["export", "import", "run-baselines", "prepare", "evaluate"])
def test_full_output_location(command, world, tmp_path, mount, cli):
    full = mount("full", "256k")
    ws = _fault_ws(world, tmp_path)
    fill(full)
    before = snapshot(ws)
    proc = cli(*FAULT_OUT[command](ws, full))
    assert_one_line_error(proc, (1, 2))  # 2: refused up front; 1: an OSError while writing
    assert snapshot(ws) == before
    assert [p.name for p in full.iterdir()] == ["filler"]  # no temp file, no empty folder


@pytest.mark.slow
def test_full_disk_second_evaluation_keeps_first_set(world, tmp_path, mount, cli):
    full = mount("full", "16m")
    ws = shutil.copytree(world.ws, tmp_path / "ws")
    preds = ws / "predictions" / "simdet-baselines.parquet"
    cli("evaluate", "--data", ws, "--predictions", preds, "--out", full / "e", check=True)
    first = snapshot(full / "e")
    fill(full)
    proc = cli("evaluate", "--data", ws, "--predictions", preds, "--k", "1", "--out", full / "e")
    assert_one_line_error(proc, (1, 2))  # 2: refused up front; 1: an OSError while writing
    assert snapshot(full / "e") == first
    (full / "filler").unlink()
    r = cli("report", "--table", "results", "--eval", full / "e", "--k", "5")
    assert r.returncode == 0, r.stderr


def test_ctrl_c_in_query_is_one_line(world, tmp_path):
    p = tiny.start_when_ready(tmp_path / "ready", "query", "-w", world.ws,
                              "SELECT count(*) FROM range(100000000000) t(a) WHERE a % 7 = 3")
    time.sleep(1.5)
    assert p.poll() is None, p.communicate()
    p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        pytest.fail("fd query ignored Ctrl-C (still running 10 s later)")
    assert p.returncode == 130, err
    assert "Traceback" not in out + err and err.strip().startswith("fd: ")
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_ctrl_c_in_train_exits_130_after_checkpoint(tmp_path):
    """Ctrl-C mid-epoch: exit 130 and a checkpoint of the step reached, not the epoch-end one
    (12 one-frame steps an epoch, so the interrupt lands inside the second epoch)."""
    import torch

    toy = make_toy_workspace(tmp_path / "toy", **{**TOY, "frames": 12})
    run, ckpt = tmp_path / "run", tmp_path / "run" / "checkpoints" / "last.pt"
    p = start("train", "--data", toy, "--out", run, "--epochs", "200", *SETS,
              "--set", "batch_size=1")
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300 and p.poll() is None and not ckpt.exists():
        time.sleep(0.02)
    if not ckpt.exists():
        p.kill()
        pytest.fail(f"no checkpoint appeared: {p.communicate()[1][-3000:]}")
    epoch_end = torch.load(ckpt, weights_only=True)["position"]
    assert epoch_end["step_in_epoch"] == 0 and epoch_end["global_step"] == 12, epoch_end
    time.sleep(1.0)  # a few steps into the second epoch
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-3000:]
    assert "Traceback" not in out + err
    reached = int(re.search(r"optimizer steps\D+(\d+)", out).group(1))
    saved = torch.load(ckpt, weights_only=True)["position"]  # a whole checkpoint
    # the Ctrl-C save: the step the run reached (without it, last.pt stays at step 12)
    assert saved["global_step"] == reached, (saved, reached)
    # a Ctrl-C after an epoch's last step, before the epoch-end bookkeeping, saves that epoch
    # with all 12 steps done: the same point as the next epoch at step 0 (seen once, step 36)
    assert saved in ({"epoch": reached // 12, "step_in_epoch": reached % 12,
                      "global_step": reached},
                     {"epoch": reached // 12 - 1, "step_in_epoch": 12, "global_step": reached}), \
        (saved, reached)


@pytest.mark.slow
def test_dataloader_worker_error_is_one_line(tmp_path):
    """A subprocess: a DataLoader worker is forked from the command's process."""
    toy = make_toy_workspace(tmp_path / "toy", **TOY)
    victim = sorted((toy / "data" / "sweeps").rglob("*.bin"))[1]
    victim.write_bytes(victim.read_bytes()[:13])  # not a whole number of points
    sets = [a for s in SMALL if not s.startswith("num_workers") for a in ("--set", s)]
    proc = fd("train", "--data", toy, "--out", tmp_path / "run", "--max-steps", "2", *sets,
              "--set", "num_workers=1", timeout=120)
    assert_one_line_error(proc, (1, 2))  # 2: refused up front; 1: an OSError while writing


@pytest.mark.slow
@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_outputs_follow_the_umask(mask, world, tmp_path):
    """Files 0o666 and folders 0o777 less the umask: a table (detect), an evaluation set (a
    folder written as a whole) and the folders created on the way."""
    ws = shutil.copytree(world.ws, tmp_path / "ws")
    o = tmp_path / "o"
    for args in (["detect", "--simulated", "--data", ws, "--split", "val",
                  "--out", o / "det" / "d.parquet"],
                 ["evaluate", "--data", ws, "--predictions",
                  ws / "predictions" / "simdet-baselines.parquet", "--out", o / "eval"]):
        proc = subprocess.run([*FD, *map(str, args)], capture_output=True, text=True,
                              preexec_fn=lambda: os.umask(mask), timeout=120, check=False)
        assert proc.returncode == 0, proc.stderr[-2000:]
    files = {p.relative_to(o).as_posix(): oct(p.stat().st_mode & 0o777)
             for p in o.rglob("*") if p.is_file()}
    dirs = {p.relative_to(tmp_path).as_posix(): oct(p.stat().st_mode & 0o777)
            for p in (o, *o.rglob("*")) if p.is_dir()}
    assert {"det/d.parquet", "eval/metrics.parquet", "eval/evaluate.json"} <= files.keys()
    assert set(files.values()) == {oct(0o666 & ~mask)}, files
    assert dirs.keys() == {"o", "o/det", "o/eval"} and set(dirs.values()) == {oct(0o777 & ~mask)}, dirs


# ---------------------------------------------------------------------------------------------
# kill -9, then a rerun equal to a clean run


def assert_same_prepare(ws: Path, clean: Path) -> None:
    for t in TABLES:
        assert snapshot(ws / t) == snapshot(clean / t), t
    a, b = (json.loads((p / "prepare.json").read_text()) for p in (ws, clean))
    for d in (a, b):
        d.pop("out", None)
        d["config"].pop("out", None)
    assert a == b
    assert not temp_leftovers(ws), temp_leftovers(ws)


@pytest.mark.slow
@pytest.mark.parametrize("point", ["first-samples-file", "first-gt-boxes-file", "1.6s"])
def test_kill_prepare_then_rerun(point, world, tmp_path, cli):
    ws = tmp_path / "ws"
    args = ["prepare", "--dataroot", world.ds, "--version", "v1.0-synth", "--out", ws,
            "--nsweeps", "2"]
    until = {"first-samples-file": appears(ws, "samples/*.parquet"),
             "first-gt-boxes-file": appears(ws, "gt_boxes/*.parquet"),
             "1.6s": after(1.6)}[point]
    assert wait_then_kill(start(*args), until), "prepare ended before the kill"
    proc = cli(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_prepare(ws, world.tables)


EVAL_FILES = ("metrics.parquet", "matches.parquet")


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.9, 1.2, 1.5])
def test_kill_evaluate_then_rerun(delay_s, world, tmp_path, cli):
    ws = shutil.copytree(world.ws, tmp_path / "ws")
    shutil.rmtree(ws / "eval")
    args = ["evaluate", "--data", ws, "--predictions",
            ws / "predictions" / "simdet-baselines.parquet", "--out", ws / "eval"]
    wait_then_kill(start(*args), after(delay_s))
    cli(*args, check=True)
    for f in EVAL_FILES:
        assert (ws / "eval" / f).read_bytes() == (world.ws / "eval" / f).read_bytes(), f
    a, b = (json.loads((p / "eval" / "evaluate.json").read_text()) for p in (ws, world.ws))
    assert a["config"] == b["config"]
    assert not temp_leftovers(ws), temp_leftovers(ws)


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [1.0, 1.3, 1.6])
def test_kill_second_evaluation_leaves_a_whole_set(delay_s, world, tmp_path, cli):
    """A second evaluation into the same --out, killed: the set is the old one or the new one."""
    ws = shutil.copytree(world.ws, tmp_path / "ws")
    preds = ws / "predictions" / "simdet-baselines.parquet"
    cli("evaluate", "--data", ws, "--predictions", preds, "--k", "1", "--out", tmp_path / "new",
       check=True)
    sets = [{f: (d / f).read_bytes() for f in EVAL_FILES} for d in (ws / "eval", tmp_path / "new")]
    wait_then_kill(start("evaluate", "--data", ws, "--predictions", preds, "--k", "1",
                         "--out", ws / "eval"), after(delay_s))
    now = {f: (ws / "eval" / f).read_bytes() for f in EVAL_FILES}
    assert now in sets, "a mixed set of old and new evaluation files"
    ks = json.loads((ws / "eval" / "evaluate.json").read_text())["config"].get("ks")
    assert ks == [[1, 5], [1]][sets.index(now)]  # evaluate.json belongs to the same set
    r = cli("report", "--table", "results", "--workspace", ws, "--k", "1")
    assert r.returncode == 0, r.stderr


def _weights(run: Path) -> dict:
    import torch

    state = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    model = state.get("model", state)
    return {k: v.clone() for k, v in model.items()}


def _train_log(run: Path) -> list:
    rows = pq.read_table(run / "train_log.parquet").to_pylist()
    return [(r["epoch"], r["step"], r["split"], r["metric"], r["value"]) for r in rows
            if r["metric"] not in ("samples_per_s", "data_share")]


@pytest.mark.slow
@pytest.mark.parametrize("point", ["config", "gt-database", "first-checkpoint"])
def test_kill_train_then_rerun(point, toy, trained, tmp_path, cli):
    import torch

    run = tmp_path / "run"
    args = ["train", "--data", toy, "--out", run, "--max-steps", "4", *SETS]
    until = {"config": appears(run, "config.json"),
             "gt-database": appears(run, "gt_database*.parquet"),
             "first-checkpoint": appears(run, "checkpoints/last.pt")}[point]
    assert wait_then_kill(start(*args), until), "train ended before the kill"
    resume = ["--resume"] if (run / "checkpoints" / "last.pt").exists() else []
    cli(*(args[:5] + ["--resume", "--max-steps", "4"] if resume else args), check=True)
    clean, got = _weights(trained.run), _weights(run)
    assert clean.keys() == got.keys()
    assert all(torch.equal(clean[k], got[k]) for k in clean)
    assert _train_log(run) == _train_log(trained.run)
    assert not temp_leftovers(run), temp_leftovers(run)


# `fd infer` killed from inside its one table write: before the bytes (an empty temp file) or
# after them, before the rename (a whole temp file). pyarrow's write_table is the write.
INFER_KILLER = """
import os, signal, sys
import pyarrow.parquet as pq
from fd.cli import main
real = pq.write_table
def write_then_die(table, where, *a, **k):
    if sys.argv[1] == "after-bytes":
        real(table, where, *a, **k)
    os.kill(os.getpid(), signal.SIGKILL)
pq.write_table = write_then_die
main(sys.argv[2:])
"""


@pytest.mark.slow
@pytest.mark.parametrize("point", ["before-bytes", "after-bytes"])
def test_kill_infer_then_rerun(point, toy, trained, tmp_path, cli):
    out = tmp_path / "out" / "det.parquet"
    args = ["infer", "--run", trained.run, "--data", toy, "--split", "train", "--out", out]
    proc = subprocess.run([sys.executable, "-c", INFER_KILLER, point, *map(str, args)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    stale = temp_leftovers(tmp_path)
    assert not out.exists() and [Path(s).name.startswith(".det.parquet.") for s in stale] == [True]
    assert (Path(stale[0]).stat().st_size > 0) == (point == "after-bytes")
    cli(*args, check=True)
    assert out.read_bytes() == trained.det.read_bytes()
    assert not temp_leftovers(tmp_path), temp_leftovers(tmp_path)
