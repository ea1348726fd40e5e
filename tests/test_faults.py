"""Faults and hostile outputs: atomic evaluation sets, workspace guards, one-line errors.

Each CLI case runs `fd.cli.main` (in-process, `tiny.run_main`; a subprocess where the process
is the point: kill -9, Ctrl-C, the umask) and asserts the exit code (2 = bad input, refused
before any work; 1 = the system failed the command while writing; 130 = interrupted), that
stderr is exactly one line `fd: error: …`, that no traceback is printed, and that the output
location is unchanged (hashed before and after).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import tiny

from pipeline.classes import KS
from pipeline.errors import FdInputError
from pipeline.io import atomic_dir, read_json, read_table, write_bytes_atomic
from pipeline.workspace import OutputKind, check_output_path

ROOT = Path(__file__).resolve().parents[1]


def fd(*args, env: dict | None = None, umask: int | None = None, timeout: float = 120):
    kw = {}
    if umask is not None:
        kw["preexec_fn"] = lambda: os.umask(umask)
    return subprocess.run([sys.executable, "-m", "fd.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})}, **kw)


def tree_hash(path: Path) -> str:
    """Hash of every name, mode and byte under `path` (or of its absence)."""
    path = Path(path)
    h = hashlib.sha256()
    if not path.exists():
        return "absent"
    items = [path] if path.is_file() else sorted(path.rglob("*"))
    for p in items:
        h.update(str(p.relative_to(path.parent)).encode())
        h.update(oct(p.stat().st_mode).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def assert_one_line_error(proc, code: int = 2, contains: str = "") -> None:
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("fd: error:"), proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr
    assert contains in lines[0], (contains, lines[0])


@pytest.fixture
def cli(capfd):
    """cli(*args): `fd ARGS` in-process (tiny.run_main)."""
    return lambda *args: tiny.run_main(capfd, *args)


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """A toy workspace (one val scene) with simdet detections, baselines and an evaluation."""
    from toyworld import make_toy_workspace

    from baselines.constant import Baseline, write_baselines
    from pipeline.evaluate import evaluate_workspace
    from pipeline.simdet import SimDetConfig, write_simdet

    root = make_toy_workspace(tmp_path_factory.mktemp("faults") / "ws", frames=12, split="val")
    det = root / "detections" / "simdet.parquet"
    write_simdet(root, det, split="val", config=SimDetConfig(seed=0))
    write_baselines(root, "simdet", [Baseline("cp"), Baseline("cv")],
                    root / "predictions" / "simdet-baselines.parquet", split="val")
    evaluate_workspace(root, root / "predictions" / "simdet-baselines.parquet",
                       out=root / "eval")
    return root


def preds(ws: Path) -> Path:
    return ws / "predictions" / "simdet-baselines.parquet"


# --- 1. the evaluation's outputs are one atomic set ----------------------------------------

def _set_of(out: Path) -> tuple[list[int], list[int]]:
    """(K of evaluate.json, K of metrics.parquet): equal for one set."""
    cfg = json.loads((out / "evaluate.json").read_text())["config"]
    ks = sorted(set(read_table(out / "metrics.parquet").column("k").to_pylist()))
    return sorted(cfg["ks"]), ks


def test_second_evaluation_replaces_the_set(ws, tmp_path, cli):
    out = tmp_path / "eval"
    for k in ("1", "1,5"):
        proc = cli("evaluate", "--data", ws, "--predictions", preds(ws), "--k", k, "--out", out)
        assert proc.returncode == 0, proc.stderr
        want = [int(v) for v in k.split(",")]
        assert _set_of(out) == (want, want)
    assert sorted(p.name for p in out.iterdir()) == ["evaluate.json", "matches.parquet",
                                                     "metrics.parquet"]
    assert [p.name for p in tmp_path.iterdir()] == ["eval"]  # no temporaries beside


KILLER = textwrap.dedent("""
    import os, signal, sys
    from fd.cli import main
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    import pipeline.evaluate.result as r
    r.EvalResult.write_matches = die
    main(sys.argv[1:])
""")


@pytest.mark.slow
def test_kill_during_evaluation_keeps_the_old_set_and_rerun_cleans(ws, tmp_path):
    out = tmp_path / "eval"
    args = ["evaluate", "--data", ws, "--predictions", preds(ws), "--out", out]
    assert fd(*args, "--k", "1").returncode == 0
    before = tree_hash(out)
    proc = subprocess.run([sys.executable, "-c", KILLER, *map(str, args), "--k", "1,5"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL
    assert tree_hash(out) == before  # metrics written into the temp folder, not into out
    stale = [p.name for p in tmp_path.iterdir() if p.name != "eval"]
    assert stale and all(n.startswith(".eval.") and n.endswith(".tmp") for n in stale)
    assert fd(*args, "--k", "1,5").returncode == 0
    assert _set_of(out) == ([1, 5], [1, 5])
    assert [p.name for p in tmp_path.iterdir()] == ["eval"]  # the stale temp folder is gone


def test_failed_evaluation_changes_nothing(ws, tmp_path, monkeypatch):
    from pipeline.evaluate import evaluate_workspace
    from pipeline.evaluate.result import EvalResult

    out = tmp_path / "eval"
    evaluate_workspace(ws, preds(ws), ks=(1,), out=out)
    before = tree_hash(out)

    def fail(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(EvalResult, "write_matches", fail)
    with pytest.raises(OSError, match="No space left"):
        evaluate_workspace(ws, preds(ws), ks=KS, out=out)
    assert tree_hash(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["eval"]


def test_atomic_dir_swaps_whole_folders(tmp_path):
    out = tmp_path / "set"
    for gen in ("old", "new"):
        with atomic_dir(out) as tmp:
            (tmp / "a").write_text(gen)
            if gen == "old":
                (tmp / "b").write_text(gen)
    assert sorted(p.name for p in out.iterdir()) == ["a"]  # nothing of the old set survives
    assert (out / "a").read_text() == "new"
    with pytest.raises(RuntimeError), atomic_dir(out) as tmp:
        (tmp / "a").write_text("broken")
        raise RuntimeError
    assert (out / "a").read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["set"]


def test_evaluation_refuses_a_folder_with_other_files(ws, tmp_path, cli):
    (tmp_path / "notes.txt").write_text("mine")
    before = tree_hash(tmp_path)
    proc = cli("evaluate", "--data", ws, "--predictions", preds(ws), "--out", tmp_path)
    assert_one_line_error(proc, 2, "notes.txt")
    assert tree_hash(tmp_path) == before


# --- 2. no output lands in a workspace table folder ------------------------------------------

@pytest.fixture(scope="module")
def run(toy, tmp_path_factory) -> Path:
    """A detector run of one step (the tiny model) on the shared toy world: `fd infer`'s
    guard must refuse a real run, one it would otherwise run."""
    from futuredet.train import train

    out = tmp_path_factory.mktemp("faults_run") / "run"
    train(tiny.config(None, "epochs=1", "validate=false", "num_workers=0", tiny.NO_CACHE), toy,
          out, max_steps=1, progress=False)
    return out


def _guard_cases(ws: Path, run: Path, tmp: Path) -> list[tuple[list, str]]:
    """(args, the exact error) of each command whose output would land in a workspace's
    table folders or record; every other input is valid, so without the guard the command
    would run and write there."""
    p = preds(ws)
    sub = tmp / "sub.json"
    if not sub.exists():
        sub.write_text(json.dumps({"meta": {"use_lidar": True}, "results": {
            t: [] for t in read_table(ws / "samples").column("sample_token").to_pylist()}}))

    def table(path, folder):
        return (f"fd: error: --out {path} lies in the table folder {folder}/ of workspace {ws}; "
                "choose another path")

    root = f"fd: error: --out {ws} is a workspace root; give a folder inside it, e.g. W/eval"
    return [
        (["evaluate", "--data", ws, "--predictions", p, "--out", ws / "samples"],
         table(ws / "samples", "samples")),
        (["evaluate", "--data", ws, "--predictions", p, "--out", ws / "gt_boxes" / "e"],
         table(ws / "gt_boxes" / "e", "gt_boxes")),
        (["evaluate", "--data", ws, "--predictions", p, "--out", ws], root),
        (["evaluate", "--data", ws, "--predictions", p, "--out", ws / "predictions"],
         (f"fd: error: --out {ws / 'predictions'} is the predictions folder of workspace {ws}; "
          "give another folder")),
        (["evaluate", "--data", ws, "--predictions", p, "--out", ws / "detections"],
         (f"fd: error: --out {ws / 'detections'} is the detections folder of workspace {ws}; "
          "give another folder")),
        (["export", "--data", ws, "--predictions", p, "--method", "simdet+cv",
          "--out", ws / "samples" / "sub.json"], table(ws / "samples" / "sub.json", "samples")),
        (["export", "--data", ws, "--predictions", p, "--method", "simdet+cv",
          "--out", ws / "prepare.json"],
         (f"fd: error: --out {ws / 'prepare.json'} would overwrite the record of workspace "
          f"{ws}; choose another path")),
        (["detect", "--simulated", "--data", ws, "--out", ws / "gt_tracks" / "toy.parquet"],
         table(ws / "gt_tracks" / "toy.parquet", "gt_tracks")),
        (["run-baselines", "--data", ws, "--detections", "simdet",
          "--out", ws / "sweeps" / "toy.parquet"], table(ws / "sweeps" / "toy.parquet", "sweeps")),
        (["report", "--table", "breakdown", "--eval", ws / "eval",
          "--out", ws / "gt_boxes" / "r.md"], table(ws / "gt_boxes" / "r.md", "gt_boxes")),
        (["prepare", "--dataroot", ws / "data", "--version", "v1.0-toy",
          "--out", ws / "samples" / "ws2"], table(ws / "samples" / "ws2", "samples")),
        (["synth", "--out", ws / "sweeps" / "d", "--scenes", "1"],
         table(ws / "sweeps" / "d", "sweeps")),
        (["synth", "--out", ws, "--scenes", "1"], root),
        (["train", "--data", ws, "--out", ws / "samples" / "run"],
         table(ws / "samples" / "run", "samples")),
        (["train", "--data", ws, "--out", ws], root),
        (["infer", "--run", run, "--data", ws, "--out", ws / "gt_boxes"],
         table(ws / "gt_boxes" / "run.parquet", "gt_boxes")),
        (["infer", "--run", run, "--data", ws, "--out", ws / "gt_boxes" / "d.parquet"],
         table(ws / "gt_boxes" / "d.parquet", "gt_boxes")),
        (["import", sub, "--format", "nuscenes-json", "--method", "m", "--data", ws,
          "--out", ws / "samples" / "m.parquet"], table(ws / "samples" / "m.parquet", "samples")),
        (["import", sub, "--format", "nuscenes-json", "--method", "m", "--data", ws,
          "--out", ws / "prepare.json"],
         (f"fd: error: --out {ws / 'prepare.json'} would overwrite the record of workspace "
          f"{ws}; choose another path")),
        (["demo", "--out", ws / "gt_tracks" / "demo"], table(ws / "gt_tracks" / "demo", "gt_tracks")),
    ]


def test_outputs_never_land_in_workspace_tables(ws, run, tmp_path, cli):
    before = tree_hash(ws)
    for args, message in _guard_cases(ws, run, tmp_path):
        proc = cli(*args)
        assert_one_line_error(proc, 2)
        assert proc.stderr.strip() == message, args
        assert tree_hash(ws) == before, args


def test_guard_resolves_symlinks(ws, tmp_path):
    link = tmp_path / "link"
    link.symlink_to(ws / "samples")
    with pytest.raises(FdInputError, match="table folder samples"):
        check_output_path(link / "x.parquet", OutputKind.FILE)
    check_output_path(ws / "detections" / "mine.parquet", OutputKind.FILE)  # the normal place
    check_output_path(ws / "eval", OutputKind.FOLDER)
    check_output_path(tmp_path / "samples" / "x", OutputKind.FOLDER)  # no workspace there


# --- 4. bounds -------------------------------------------------------------------------------

@pytest.mark.parametrize("args, contains", [
    (["--k", "20000"], "1..100"),
    (["--k", "0"], "1..100"),
    (["--k", "1," + "9" * 40], "1..100"),
    (["--horizon-steps", "7"], "horizon-steps"),
    (["--horizon-steps", "99999999999999999999999"], "horizon-steps"),
])
def test_evaluate_bounds(ws, tmp_path, args, contains, cli):
    out = tmp_path / "e"
    proc = cli("evaluate", "--data", ws, "--predictions", preds(ws), "--out", out, *args)
    assert_one_line_error(proc, 2, contains)
    assert not out.exists()


@pytest.mark.parametrize("args, contains", [
    (["train", "--epochs", "0"], "--epochs"),
    (["train", "--epochs", "-1"], "--epochs"),
    (["train", "--max-steps", "-5"], "--max-steps"),
    (["train", "--device", "tpu"], "--device"),
    (["train", "--set", "batch_size=0"], "train.batch_size must be in 1..256"),
    (["train", "--set", "epochs=99999999999999999999999"], "train.epochs"),
    (["train", "--set", "lr_max=nan"], "train.lr_max"),
    (["infer", "--batch-size", "0"], "--batch-size"),
    (["infer", "--device", "cuda:x"], "--device"),
    (["prepare", "--workers", "0"], "--workers"),
    (["synth", "--workers", "0"], "--workers"),
    (["synth", "--scenes", "99999999999999999999999"], "--scenes"),
    (["detect", "--simulated", "--seed", "99999999999999999999999"], "--seed"),
    (["demo", "--workers", "0"], "--workers"),
])
def test_option_bounds(ws, tmp_path, args, contains, cli):
    out = tmp_path / "out"
    base = {"train": ["--data", ws, "--out", out],
            "infer": ["--run", tmp_path / "run", "--data", ws, "--out", out / "x.parquet"],
            "prepare": ["--dataroot", ws / "data", "--version", "v1.0-toy", "--out", out],
            "synth": ["--out", out], "detect": ["--data", ws, "--out", out / "d.parquet"],
            "demo": ["--out", out]}[args[0]]
    proc = cli(args[0], *base, *args[1:])
    assert_one_line_error(proc, 2, contains)
    assert not out.exists()


def test_bounds_are_in_help(cli):
    text = cli("evaluate", "--help").stdout + cli("train", "--help").stdout
    assert "1..100" in text and "cuda:N" in text and "1<=x<=10000" in text


# --- 5. faults: one line, nothing written ----------------------------------------------------

def test_deep_json_is_one_error(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(FdInputError, match="nested too deeply"):
        read_json(deep, "config")
    (tmp_path / "bad.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(FdInputError, match="not valid JSON"):
        read_json(tmp_path / "bad.json", "config")


def test_corrupt_table_fails_only_queries_that_read_it(ws, tmp_path, cli):
    import shutil

    w = tmp_path / "w"
    for name in ("samples", "gt_tracks", "prepare.json"):
        src = ws / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, w / name)
    bad = w / "gt_tracks" / "toy.parquet"
    bad.write_bytes(bad.read_bytes()[:100])  # truncated: no footer
    ok = cli("query", "-w", w, "SELECT count(*) AS n FROM samples", "--format", "json")
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)[0]["n"] == 12
    proc = cli("query", "-w", w, "SELECT sample_token FROM gt_tracks")
    assert_one_line_error(proc, 2, "cannot read table gt_tracks")
    assert str(bad) in proc.stderr


def test_report_reads_past_a_corrupt_matches_file(ws, tmp_path, cli):
    import shutil

    e = tmp_path / "eval"
    shutil.copytree(ws / "eval", e)
    (e / "matches.parquet").write_bytes(b"PAR1 not parquet")
    proc = cli("report", "--table", "breakdown", "--eval", e)
    assert proc.returncode == 0, proc.stderr
    assert "cv" in proc.stdout


@pytest.mark.slow
def test_written_files_follow_the_umask(ws, tmp_path):
    for mask, mode in ((0o022, 0o644), (0o077, 0o600), (0o002, 0o664)):
        out = tmp_path / f"sub{mask:o}.json"
        proc = fd("export", "--data", ws, "--predictions", preds(ws), "--method",
                  "simdet+cv", "--out", out, umask=mask)
        assert proc.returncode == 0, proc.stderr
        assert out.stat().st_mode & 0o777 == mode
    proc = fd("evaluate", "--data", ws, "--predictions", preds(ws), "--out", tmp_path / "e",
              umask=0o022)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "e").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "e" / "metrics.parquet").stat().st_mode & 0o777 == 0o644


def test_stale_temporaries_are_removed_by_the_next_write(tmp_path):
    target = tmp_path / "t.json"
    stale = [tmp_path / ".t.json.abc123.tmp", tmp_path / ".t.json.x.tmp"]
    stale[0].write_text("left by kill -9")
    stale[1].mkdir()
    keep = tmp_path / ".other.json.abc.tmp"
    keep.write_text("another target's")
    write_bytes_atomic(b"{}", target)
    assert not any(p.exists() for p in stale) and keep.exists()


def test_failed_command_leaves_no_output_folder(ws, tmp_path, cli):
    out = tmp_path / "a" / "b" / "eval"
    proc = cli("evaluate", "--data", ws, "--predictions", tmp_path / "missing.parquet",
              "--out", out)
    assert_one_line_error(proc, 2)
    assert not (tmp_path / "a").exists()


@pytest.fixture(scope="module")
def mounts(tmp_path_factory):
    """A read-only and a full (64 KiB) tmpfs; skipped where mounting is not allowed."""
    base = tmp_path_factory.mktemp("mnt")
    ro, full = base / "ro", base / "full"
    ro.mkdir()
    full.mkdir()
    done = []
    try:
        for path, opts in ((ro, "size=64k,ro"), (full, "size=64k")):
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip() or r.returncode}")
            done.append(path)
        yield ro, full
    finally:
        for path in done:
            subprocess.run(["umount", str(path)], capture_output=True)


def _write_cases(ws: Path, where: Path) -> list[tuple[list, Path]]:
    p = preds(ws)
    return [
        (["evaluate", "--data", ws, "--predictions", p, "--out", where / "e"], where / "e"),
        (["export", "--data", ws, "--predictions", p, "--method", "simdet+cv",
          "--out", where / "s.json"], where / "s.json"),
        (["detect", "--simulated", "--data", ws, "--out", where / "d.parquet"],
         where / "d.parquet"),
        (["run-baselines", "--data", ws, "--detections", "simdet",
          "--out", where / "p.parquet"], where / "p.parquet"),
        (["report", "--table", "breakdown", "--eval", ws / "eval",
          "--out", where / "r.md"], None),
        (["import", where / "missing.json", "--format", "nuscenes-json", "--method", "m",
          "--data", ws, "--out", where / "i.parquet"], where / "i.parquet"),
    ]


def test_read_only_output_location(ws, mounts, cli):
    ro, _ = mounts
    for args, _target in _write_cases(ws, ro):
        proc = cli(*args)
        assert_one_line_error(proc, 2)
        assert list(ro.iterdir()) == []


def test_full_output_location(ws, mounts, tmp_path, cli):
    _, full = mounts
    (full / "filler").write_bytes(b"x" * 60_000)
    try:
        for args, target in _write_cases(ws, full)[:4]:
            proc = cli(*args)
            assert_one_line_error(proc, 1, f"cannot write {target}: No space left on device")
            assert sorted(p.name for p in full.iterdir()) == ["filler"]
    finally:
        (full / "filler").unlink()


def test_ctrl_c_in_query_exits_130(ws, tmp_path):
    import time

    proc = tiny.start_when_ready(tmp_path / "ready", "query", "-w", ws,
                                 "SELECT count(*) FROM range(100000000000) t(x) WHERE x % 7 = 3")
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip() == "fd: interrupted" and out == ""
