"""`fd demo` on the default simulated world: the paper's Table 1 finding, end to end.

The constant-position forecaster that reports only stationary detections ("cp-static") games
ADE/FDE at recall — lower ADE@60 and FDE@60 than constant velocity — yet its AP_f on moving
cars is 0 and its mAP_f is below constant velocity's. Runs the whole demo once (≈ 2 min).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import pytest

from fd.cli import main
from fd.demo import LABELS, DemoConfig, demo_stages, run_demo
from reports.query import connect_workspace


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    yield run_demo(DemoConfig(out=out))
    shutil.rmtree(out, ignore_errors=True)  # the default world's LiDAR files: ≈ 4 GB


SMALL = {"scenes": 3, "duration_s": 6.0}  # one val scene of 13 keyframes


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A clean demo of a small world (read only: a test that writes copies it)."""
    out = tmp_path_factory.mktemp("small") / "ws"
    return run_demo(DemoConfig(out=out, **SMALL))


def _metric(con, method, metric, subclass="all", k=1, cls="car"):
    rows = con.execute(
        "SELECT value FROM metrics WHERE method = ? AND metric = ? AND subclass = ? AND k = ? "
        "AND \"class\" = ? AND threshold_m IS NULL", [method, metric, subclass, k, cls]).fetchall()
    assert len(rows) == 1, (method, metric, subclass, rows)
    return rows[0][0]


def test_table1_finding(demo):
    con = connect_workspace(demo.out)
    cps, cv = "simdet+cp-static", "simdet+cv"
    for m in ("ADE@60", "FDE@60"):
        a, b = _metric(con, cps, m), _metric(con, cv, m)
        assert a is not None and b is not None
        assert a < b, (m, a, b)
    assert _metric(con, cps, "AP_f", "linear") == 0.0
    assert _metric(con, cps, "AP_f", "nonlinear") == 0.0
    assert _metric(con, cps, "AP_f", "mean") < _metric(con, cv, "AP_f", "mean")
    # the world has enough moving cars for the finding to mean something
    n = con.execute("""SELECT count(*) FILTER (subclass IN ('linear','nonlinear')), count(*)
        FROM gt_tracks JOIN samples USING (sample_token)
        WHERE split = 'val' AND "class" = 'car' AND complete""").fetchone()
    assert n[0] >= 100 and n[0] < n[1]


def test_outputs(demo):
    for name in ("breakdown.md", "breakdown_car.md", "results_car.md", "pr_car_k1.png", "bev.png"):
        assert (demo.out / "reports" / name).stat().st_size > 0, name
    breakdown = (demo.out / "reports" / "breakdown_car.md").read_text()
    assert "simdet+cp-static" in breakdown
    # every AP cell with its 95 % interval: "value [low, high]"
    assert len(re.findall(r"\d+\.\d \[\d+\.\d, \d+\.\d\]", breakdown)) >= 12
    record = json.loads((demo.out / "demo.json").read_text())
    assert record["config"]["scenes"] == 20
    assert demo.skipped == []


def test_methods_rows(demo):
    """The demo's detections and predictions are traceable like fd detect's and run-baselines'."""
    con = connect_workspace(demo.out)
    rows = con.execute("SELECT method, producer, kind, source_method IS NULL FROM methods "
                       "ORDER BY method").fetchall()
    assert [r[:3] for r in rows] == [
        ("simdet", "detect --simulated", "detections"),
        ("simdet+cp", "run-baselines", "predictions"),
        ("simdet+cp-static", "run-baselines", "predictions"),
        ("simdet+cv", "run-baselines", "predictions")]
    seeds = con.execute("SELECT value FROM method_settings WHERE method = 'simdet' "
                        "AND key = 'seed'").fetchall()
    assert seeds == [("0",)]
    split = con.execute("SELECT value FROM method_settings WHERE method = 'simdet+cv' "
                        "AND key = 'split'").fetchall()
    assert split == [("val",)]


def test_rerun_reuses_every_stage(small, tmp_path):
    """The small clean demo, copied (a moved workspace is reused as well)."""
    assert small.skipped == []
    metrics = (small.out / "eval" / "metrics.parquet").read_bytes()
    # one val scene of 13 keyframes: 2 segments, so intervals (AP cells "v [low, high]")
    assert re.search(r"\d \[\d+\.\d, \d+\.\d\]", (small.out / "reports" / "breakdown_car.md")
                     .read_text())
    small = DemoConfig(out=shutil.copytree(small.out, tmp_path / "ws"), **SMALL)
    again = run_demo(small)
    assert set(again.skipped) == {"synth", "prepare", "detect (simulated)", "baselines",
                                  "evaluate", "report"}
    assert (small.out / "eval" / "metrics.parquet").read_bytes() == metrics
    # the issue-34 case: another world into an existing workspace is refused, never reused
    before = _mtimes(small.out)
    code, err = _cli(["demo", "--out", small.out, "--scenes", "2", "--seed", "1",
                      "--duration-s", "6"])
    assert code == 2 and err.count("\n") == 1, err
    assert err == (f"fd: error: {small.out} holds another demo: synth was run with other "
                   "settings (scenes: 3 → 2); give another --out or remove it\n")
    assert _mtimes(small.out) == before
    # a workspace of an fd that recorded no keys: refused as well
    shutil.rmtree(small.out / "state")
    before = _mtimes(small.out)
    code, err = _cli(["demo", "--out", small.out, "--scenes", "3", "--duration-s", "6"])
    assert code == 2 and err.count("\n") == 1 and "recorded no stage key" in err, err
    assert _mtimes(small.out) == before


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["prepare"])
def test_kill_9_inside_a_stage_then_rerun_equals_a_clean_run(small, tmp_path, stage):
    """`fd demo` killed with -9 while a stage runs (its .running.json is there, its record not):
    the rerun keeps the stages before it, reruns it and those after, and the metrics equal a
    clean run's to the byte."""
    import signal
    import time

    args = ["--scenes", str(SMALL["scenes"]), "--duration-s", str(SMALL["duration_s"])]
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "fd.cli", "demo", "--out", killed, *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    running = killed / "state" / f"{stage}.running.json"
    t0 = time.monotonic()
    while not running.exists():
        assert proc.poll() is None and time.monotonic() - t0 < 600, proc.stderr.read()[-2000:]
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert not (killed / "state" / f"{stage}.json").exists()
    assert not (killed / "eval" / "metrics.parquet").exists()
    order = [s.name for s in demo_stages(DemoConfig(out=killed))]
    rerun = run_demo(DemoConfig(out=killed, **SMALL))
    assert rerun.skipped == [LABELS[n] for n in order[:order.index(stage)]]
    assert not running.exists()
    assert small.skipped == []  # the clean run
    assert ((killed / "eval" / "metrics.parquet").read_bytes()
            == (small.out / "eval" / "metrics.parquet").read_bytes())


def test_demo_keys_follow_every_setting_but_workers(tmp_path):
    """Every stage's key changes with the world (scenes, seed) — the synth key chains down —
    and none with --workers, which changes no output."""
    keys = lambda **kw: [s.key for s in demo_stages(DemoConfig(out=tmp_path, **kw))]
    default = keys()
    assert len(set(default)) == 6
    for other in (keys(scenes=5, seed=1), keys(scenes=5), keys(seed=1), keys(duration_s=10.0)):
        assert all(a != b for a, b in zip(default, other, strict=True))
    assert keys(workers=1) == default


def _mtimes(root):
    return {str(p): p.stat().st_mtime_ns for p in sorted(root.rglob("*"))}


def _cli(argv):
    import contextlib
    import io

    err = io.StringIO()
    with pytest.raises(SystemExit) as exc, contextlib.redirect_stderr(err):
        main([str(a) for a in argv])
    return exc.value.code, err.getvalue()


def test_cli_bad_output_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    proc = subprocess.run([sys.executable, "-m", "fd.cli", "demo", "--out",
                           str(tmp_path / "file" / "ws")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("fd: error: output folder is not writable")
