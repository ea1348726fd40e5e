"""fd.executors without a cluster: the job graph's order and its refusals, the
[executor.slurm] table and options → each job's resources, the generated sbatch script (its
lines; run by bash it runs the one command and returns its exit status), the local executor
(N at once, dependencies, a failure stopping only what needs it, threads divided, GPU
pinning), and `--executor slurm` without sbatch. Jobs are tests/fake_stage.py runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fd.executors import (
    Job,
    Launcher,
    SlurmResources,
    blocked_by,
    check_graph,
    parse_slurm_table,
    render_script,
    run_local,
    submit,
    with_options,
)
from pipeline.errors import FdInputError

TESTS = Path(__file__).resolve().parent
FAKE = Launcher(module="fake_stage")


@pytest.fixture
def fake_path(monkeypatch):
    """tests/ on the subprocesses' PYTHONPATH, so `python -m fake_stage` runs."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(TESTS), str(TESTS.parent), os.environ.get("PYTHONPATH", "")]))


def stage(d: Path, name: str, *needs: str, sleep: float = 0.0, fail: bool = False,
          kind: str = "", family: str | None = None) -> Job:
    argv = ["--out", str(d / f"{name}.json"), "--text", name, "--sleep", str(sleep),
            "--started", str(d / f"{name}.started")]
    for n in needs:
        argv += ["--read", str(d / f"{n}.json")]
    return Job(name, tuple(argv + (["--fail"] if fail else [])), needs=needs,
               done=(d / f"{name}.json").is_file(), kind=kind, family=family)


def result(d: Path, name: str) -> dict:
    return json.loads((d / f"{name}.json").read_text())


def test_graph_order_and_refusals():
    a, b, c = Job("a", ("x",)), Job("b", ("x",), needs=("c",)), Job("c", ("x",), needs=("a",))
    assert [j.name for j in check_graph([b, a, c])] == ["a", "c", "b"]
    assert blocked_by([a, b, c], {"a"}) == {"b", "c"}
    assert blocked_by([a, b, c], {"c"}) == {"b"}
    for jobs, msg in [([a, a], "two jobs named 'a'"),
                      ([b], "needs 'c', which is no job"),
                      ([Job("a", ("x",), needs=("b",)), Job("b", ("x",), needs=("a",))],
                       "cycle through"),
                      ([Job("a b", ("x",))], "job 'a b'"), ([Job("a", ())], "no command")]:
        with pytest.raises(FdInputError, match=msg):
            check_graph(jobs)


TABLE = {"partition": "gpu", "account": "lab", "cpus": 8, "mem": "32G", "time": "04:00:00",
         "extra": ["--qos=normal"], "futuredet": {"gpus": 8, "time": "2-00:00:00"},
         "trajectron": {"cpus": 4}}


def test_resources_per_family_and_kind_options_override():
    spec = parse_slurm_table(TABLE)
    train = spec.for_job(Job("train-v", ("x",), kind="train", family="futuredet"))
    assert train == SlurmResources(partition="gpu", account="lab", gpus=8, cpus=8, mem="32G",
                                   time="2-00:00:00", extra=("--qos=normal",))
    infer = spec.for_job(Job("infer-v", ("x",), kind="infer", family="futuredet"))
    assert infer.gpus == 1 and infer.time == "2-00:00:00"  # inference: one GPU at most
    assert spec.for_job(Job("evaluate", ("x",), kind="evaluate")).gpus == 0
    assert spec.for_job(Job("train-t", ("x",), kind="train", family="trajectron")).cpus == 4
    cli = with_options(spec, partition="big", gpus=2, extra=["--exclusive"], mem=None)
    r = cli.for_job(Job("train-v", ("x",), kind="train", family="futuredet"))
    assert (r.partition, r.gpus, r.time, r.extra) == ("big", 2, "2-00:00:00",
                                                      ("--qos=normal", "--exclusive"))
    assert parse_slurm_table({}).for_job(Job("a", ("x",))) == SlurmResources()


@pytest.mark.parametrize("table,msg", [
    ({"partitoin": "gpu"}, r"\[executor.slurm\] unknown key 'partitoin'"),
    ({"futuredet": {"gpus": -1}}, r"\[executor.slurm.futuredet\] gpus: expected an integer"),
    ({"futuredet": {"futuredet": {}}}, r"futuredet\] unknown key 'futuredet'"),
    ({"cpus": 0}, "cpus: expected an integer in 1..1024"),
    ({"cpus": True}, "cpus: expected an integer"),
    ({"mem": "lots"}, "mem: expected memory"),
    ({"time": "4h"}, "time: expected a time"),
    ({"partition": "gpu\n#SBATCH --x"}, "partition: expected a partition name"),
    ({"extra": ["--qos=a\n--b"]}, "is not one sbatch option"),
    ({"extra": "--qos=a"}, "extra: expected a list"),
    ({"faf": 3}, "faf must be a table"),
    ("gpu", "must be a table"),
])
def test_bad_slurm_table_is_one_line(table, msg):
    with pytest.raises(FdInputError, match=msg) as exc:
        parse_slurm_table(table)
    assert "\n" not in str(exc.value)


def test_bad_options():
    with pytest.raises(FdInputError, match="--gpus: expected an integer in 0..64"):
        with_options(parse_slurm_table({}), gpus=65)
    with pytest.raises(FdInputError, match="--sbatch: '-x' is not one sbatch option"):
        with_options(parse_slurm_table({}), extra=["-x"])


def test_script_lines_and_torchrun_for_multi_gpu_training(tmp_path):
    res = SlurmResources(partition="gpu", account="lab", gpus=4, cpus=16, mem="64G",
                         time="1-00:00:00", extra=("--qos=high",))
    job = Job("train-voxel", ("experiment", "run", "a b.toml", "--stage", "train-voxel"),
              kind="train", family="futuredet")
    text = render_script(job, res, Launcher(python="/venv/bin/python"), folder=tmp_path / "s",
                         cwd=Path("/work dir"), title="table2")
    for line in ["#SBATCH --job-name=fd-table2-train-voxel", "#SBATCH --partition=gpu",
                 "#SBATCH --account=lab", "#SBATCH --gres=gpu:4", "#SBATCH --cpus-per-task=16",
                 "#SBATCH --mem=64G", "#SBATCH --time=1-00:00:00", "#SBATCH --qos=high",
                 "#SBATCH --kill-on-invalid-dep=yes",
                 f"#SBATCH --output={tmp_path}/s/logs/train-voxel-%j.out", "cd '/work dir'", "export OMP_NUM_THREADS=4"]:
        assert line in text.splitlines(), line
    assert "/venv/bin/python -m torch.distributed.run --standalone --nproc-per-node=4 -m " \
           "fd.cli experiment run 'a b.toml' --stage train-voxel &" in text
    infer = render_script(Job("infer-voxel", ("experiment",), kind="infer"), res,
                          Launcher(python="/p"), folder=tmp_path, cwd=tmp_path, title="t")
    assert "/p -m fd.cli experiment &" in infer and "torch.distributed" not in infer
    plain = render_script(Job("report", ("x",)), SlurmResources(), Launcher(python="/p"),
                          folder=tmp_path, cwd=tmp_path, title="t")
    assert not any(s in plain for s in ("--partition", "--gres", "--mem", "--time",
                                        "--account"))


def test_script_runs_its_command_and_returns_its_status(tmp_path, fake_path):
    for fail in (False, True):
        job = stage(tmp_path, f"s{int(fail)}", fail=fail)
        text = render_script(job, SlurmResources(cpus=2), FAKE, folder=tmp_path,
                             cwd=tmp_path, title="t")
        script = tmp_path / f"{job.name}.sbatch"
        script.write_text(text)
        r = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60,
                           check=False)
        assert r.returncode == (1 if fail else 0), r.stderr
        assert (tmp_path / f"{job.name}.json").is_file() is not fail
        if not fail:
            assert result(tmp_path, job.name)["omp"] == "2"


def test_local_runs_n_at_once_in_dependency_order(tmp_path, fake_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    jobs = [stage(tmp_path, "a", sleep=1.5), stage(tmp_path, "b", sleep=1.5),
            stage(tmp_path, "c", "a", "b")]
    lines = []
    r = run_local(jobs, 2, tmp_path, launcher=FAKE, gpus=[], cores=4, echo=lines.append)
    assert r.states == {"a": "done", "b": "done", "c": "done"}, lines
    a, b, c = (result(tmp_path, n) for n in "abc")
    assert a["start"] < b["end"] and b["start"] < a["end"]  # a and b overlapped
    assert c["start"] >= max(a["end"], b["end"]) and c["read"] == ["a", "b"]
    assert {a["omp"], b["omp"], c["omp"]} == {"2"}  # 4 cores / 2 jobs
    assert (tmp_path / "local" / "logs" / "c.log").read_text().startswith("fake_stage: wrote")
    again = run_local([stage(tmp_path, n) for n in "abc"], 2, tmp_path, launcher=FAKE,
                      gpus=[], echo=lines.append)
    assert again.states == {"a": "done", "b": "done", "c": "done"}
    assert result(tmp_path, "c")["end"] == c["end"]  # done jobs are not rerun
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's count is kept
    run_local([stage(tmp_path, "d")], 2, tmp_path, launcher=FAKE, gpus=[], cores=4,
              echo=lines.append)
    assert result(tmp_path, "d")["omp"] == "3"


def test_local_failure_stops_only_what_needs_it(tmp_path, fake_path):
    jobs = [stage(tmp_path, "bad", fail=True), stage(tmp_path, "after", "bad"),
            stage(tmp_path, "later", "after"), stage(tmp_path, "other", sleep=0.5),
            stage(tmp_path, "other2", "other")]
    lines = []
    r = run_local(jobs, 2, tmp_path, launcher=FAKE, gpus=[], echo=lines.append)
    assert r.states == {"bad": "failed", "after": "skipped", "later": "skipped",
                        "other": "done", "other2": "done"}
    assert r.failed == ["bad"]
    assert any("FAILED bad (exit 1): fake_stage: failing as asked" in ln for ln in lines)
    assert not (tmp_path / "after.started").exists()


def test_local_pins_each_job_to_its_own_gpu(tmp_path, fake_path):
    jobs = [stage(tmp_path, f"g{i}", sleep=1.0) for i in range(4)]
    r = run_local(jobs, 3, tmp_path, launcher=FAKE, gpus=["5", "7"], echo=lambda m: None)
    assert set(r.states.values()) == {"done"}
    recs = [result(tmp_path, f"g{i}") for i in range(4)]
    assert {x["cuda"] for x in recs} == {"5", "7"}
    for x in recs:  # two GPUs: never two jobs on one GPU at once
        same = [y for y in recs if y is not x and y["cuda"] == x["cuda"]]
        assert all(y["start"] >= x["end"] or y["end"] <= x["start"] for y in same)


@pytest.mark.parametrize("n", [0, -1, 257, True])
def test_jobs_out_of_range(tmp_path, n):
    with pytest.raises(FdInputError, match="--jobs: expected an integer in 1..256"):
        run_local([stage(tmp_path, "a")], n, tmp_path, launcher=FAKE)
    assert list(tmp_path.iterdir()) == []


def test_slurm_without_sbatch_is_one_line_nothing_written(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(FdInputError, match="`sbatch` not found on PATH"):
        submit([stage(tmp_path, "a")], parse_slurm_table({}), tmp_path / "E", title="t")
    assert not (tmp_path / "E").exists()


def test_fake_stage_refuses_a_missing_input(tmp_path, fake_path):
    r = subprocess.run([sys.executable, "-m", "fake_stage", "--out", str(tmp_path / "x"),
                        "--text", "x", "--read", str(tmp_path / "nope")], capture_output=True,
                       text=True, check=False, timeout=60)
    assert r.returncode == 3 and "missing" in r.stderr
