"""`fd experiment run --executor local --jobs N | --executor slurm` on the tiny table2 grid
(tests/data/table2_tiny.toml; toy world; --max-steps 2), on the variants `GRID` selects (every
stage kind; 11 of its 15 stages: each stage process pays a start-up): `--jobs 2` gives the
metrics of one process at the same thread count; on a real one-node Slurm
(tests/slurm_cluster.py) the jobs and their afterok dependencies give the same metrics, a
failing variant shows failed while the others finish, a training cancelled with scancel
mid-way resumes on the rerun with the metrics of an uncancelled run, a training signalled
mid-epoch (`scancel --batch --signal=INT`) or past its time limit (`--time 1`: TIMEOUT in
status) checkpoints the step it was on and the rerun resumes from it; bad input (--jobs 0, no
sbatch, an unknown partition, a bad [executor.slurm] table) is one line with nothing written
or submitted."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from test_executors_slurm import slurm  # noqa: F401 (the module-scoped cluster fixture)
from tiny import TOY, experiment_world, main_ok
from toyworld import make_toy_workspace

from fd.cli import main
from fd.executors.grid import grid_jobs_status

TINY = (Path(__file__).parent / "data" / "table2_tiny.toml").read_text()
STAGES = {"train-futuredet", "infer-futuredet", "infer-futuredet-paper", "train-faf",
          "infer-faf", "train-voxel", "infer-voxel", "train-detector", "infer-detector",
          "baselines-detector", "track-detector", "train-trajectron", "infer-trajectron",
          "evaluate", "report"}
# a decode-only variant (its base's training), the detector + baselines, the tracker and
# Trajectron++ on its tracks, evaluate, report: every stage kind (FaF* and the voxel encoder
# are the same kinds; FaF* runs on Slurm in the failing-variant test)
GRID = ("--only", "futuredet-paper", "--only", "detector", "--only", "trajectron")
GRID_STAGES = STAGES - {"train-faf", "infer-faf", "train-voxel", "infer-voxel"}


def fd_one_thread(*argv) -> None:
    """`fd ARGV` in this process with one torch thread (the executors' runs are compared at
    one thread; the worker's count is restored after). In-process: a subprocess would add
    only its start-up."""
    from pipeline.checkpoints import torch_threads

    with torch_threads(1):
        main_ok(*argv)


def run(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    return exc.value.code, capsys.readouterr().err


def metrics(e: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return sorted(pq.read_table(e / "eval" / "metrics.parquet").to_pylist(),
                  key=lambda r: tuple(str(v) for v in r.values()))


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """The toy workspace and the tiny table2 TOML."""
    return experiment_world(tmp_path_factory.mktemp("tiny"), TINY, "table2_tiny.toml")


@pytest.fixture(scope="module")
def tiny(toy):
    """`toy` and its grid run in one process with one torch thread (the reference every
    executor must match; slow tests only)."""
    ws, toml = toy
    e = toml.parent / "E1"
    fd_one_thread("experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2", *GRID)
    return ws, toml, e


@pytest.fixture
def one_thread(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parents[1]))


@pytest.mark.slow
def test_jobs_2_gives_the_one_process_metrics(tiny, tmp_path, capsys, one_thread):
    ws, toml, clean = tiny
    e = tmp_path / "E"
    t0 = time.monotonic()
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2",
                     *GRID, "--jobs", "2"], capsys)
    print(f"--jobs 2: {time.monotonic() - t0:.1f} s")
    assert code == 0, err
    assert "11 stage(s) to run, up to 2 at once" in err
    assert metrics(e) == metrics(clean)
    assert (e / "report.md").read_text() == (clean / "report.md").read_text()
    assert {p.stem for p in (e / "local" / "logs").glob("*.log")} == GRID_STAGES
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2",
                     *GRID, "--jobs", "2"], capsys)
    assert code == 0 and "0 stage(s) to run" in err  # complete: nothing reruns


@pytest.mark.parametrize("args,msg", [
    (["--jobs", "0"], "--jobs: expected an integer in 1..256, got 0"),
    (["--jobs", "2", "--executor", "slurm"], "--jobs is for --executor local"),
    (["--partition", "gpu"], "--partition is for --executor slurm"),
    (["--executor", "slurm", "--gpus", "-1"], "--gpus: expected an integer in 0..64"),
])
def test_bad_executor_options_one_line_nothing_written(toy, tmp_path, capsys, args, msg):
    ws, toml = toy
    e = tmp_path / "E"
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, *args], capsys)
    assert code == 2 and err.count("\n") == 1 and msg in err, err
    assert not e.exists()


def test_slurm_without_sbatch_one_line_nothing_written(toy, tmp_path, capsys, monkeypatch):
    ws, toml = toy
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    e = tmp_path / "E"
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--executor",
                     "slurm"], capsys)
    assert code == 2 and err.count("\n") == 1 and "`sbatch` not found on PATH" in err
    assert not e.exists()


def test_bad_executor_table_one_line(toy, tmp_path, capsys):
    ws, _ = toy
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY + '\n[executor.slurm.futuredet]\ngpus = "eight"\n')
    e = tmp_path / "E"
    code, err = run(["experiment", "run", bad, "--data", ws, "--out", e], capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert "bad.toml: [executor.slurm.futuredet] gpus: expected an integer" in err
    assert not e.exists()


def test_slurm_unknown_partition_relayed_nothing_submitted(slurm, toy, tmp_path, capsys):  # noqa: F811
    ws, toml = toy
    before = slurm.job_ids()
    e = tmp_path / "E"
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--executor",
                     "slurm", "--partition", "nope"], capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert "fd: error: sbatch refused job train-futuredet: invalid partition specified: nope" \
        in err
    assert not e.exists() and slurm.job_ids() == before


def torch_position(ckpt: Path) -> int:
    """The global step of a run's last checkpoint."""
    from fd.experiment.run import position

    return position(ckpt.parents[1])["global_step"]


def wait_done(toml: Path, e: Path, timeout_s: float = 900.0) -> dict[str, str]:
    from fd.experiment import load_experiment

    spec = load_experiment(toml)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = grid_jobs_status(spec, e)
        if not any(s.queued for s in st):
            return {s.name: s.state for s in st}
        time.sleep(1.0)
    raise AssertionError(f"still queued after {timeout_s} s")


SLURM = ["--executor", "slurm", "--cpus", "1", "--mem", "2G"]


@pytest.mark.slow
def test_slurm_grid_gives_the_local_metrics(slurm, tiny, tmp_path, capsys, one_thread):  # noqa: F811
    ws, toml, clean = tiny
    e = tmp_path / "E"
    t0 = time.monotonic()
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2",
                     *GRID, *SLURM], capsys)
    assert code == 0, err
    print(err)
    print(slurm.queue())
    assert err.count("submitted job") == 11
    assert "report: submitted job" in err
    states = wait_done(toml, e)
    print(f"slurm grid: {time.monotonic() - t0:.1f} s")
    assert states == {**dict.fromkeys(STAGES, "not submitted"),
                      **dict.fromkeys(GRID_STAGES, "done")}, states
    assert metrics(e) == metrics(clean)
    assert (e / "report.md").read_text() == (clean / "report.md").read_text()
    code, err = run(["experiment", "status", toml, "--out", e], capsys)
    assert code == 0
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2",
                     *GRID, *SLURM], capsys)
    assert code == 0 and "submitted" not in err  # all done: nothing submitted


@pytest.mark.slow
def test_slurm_failing_variant_others_finish(slurm, toy, tmp_path, capsys, one_thread):  # noqa: F811
    ws, _ = toy
    toml = tmp_path / "with_bad.toml"
    toml.write_text(TINY + '\n[variants.bad]\nset = { "model.map_channel" = true }\n')
    e = tmp_path / "E"
    # the failing variant beside another trained one, FaF* (not the whole grid: every job pays
    # a process start-up; the grid test above runs the other stage kinds)
    only = ["--only", "bad", "--only", "faf"]
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, "--max-steps", "2",
                     *only, *SLURM], capsys)
    assert code == 0, err
    states = wait_done(toml, e)
    print(states)
    assert states["train-bad"] == "failed"
    assert states["infer-bad"] == states["evaluate"] == states["report"] == "cancelled"
    others = {"train-faf", "infer-faf"}  # what the selected variants need, the bad one's aside
    assert {s for s, st in states.items() if st == "done"} == others, states
    assert {s for s, st in states.items() if st == "not submitted"} == \
        STAGES - others - {"evaluate", "report"}, states
    log = next((e / "slurm" / "logs").glob("train-bad-*.out")).read_text()
    assert "fd: error: scene table (model.map_channel) not found" in log
    code, err = run(["experiment", "status", toml, "--out", e], capsys)
    assert code == 0


ONLY = ("train-futuredet", "infer-futuredet", "evaluate", "report")
CANCEL = TINY.replace("epochs = 1, batch_size = 1", "epochs = 12, batch_size = 1")


@pytest.mark.slow
def test_slurm_cancelled_training_resumes_with_identical_metrics(slurm, toy, tmp_path,  # noqa: F811
                                                                 capsys, one_thread):
    ws, _ = toy
    toml = tmp_path / "long.toml"
    toml.write_text(CANCEL)
    only = ["--only", "futuredet"]  # the base's training (48 steps), its decoding
    ref = tmp_path / "ref"
    fd_one_thread("experiment", "run", toml, "--data", ws, "--out", ref, *only)
    e = tmp_path / "E"
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, *only, *SLURM],
                    capsys)
    assert code == 0, err
    ckpt = e / "runs" / "futuredet" / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 600
    while not ckpt.exists() and time.monotonic() < deadline:  # an epoch done: mid-training
        time.sleep(0.05)
    assert ckpt.exists()
    from fd.experiment import load_experiment

    spec = load_experiment(toml)
    st = {s.name: s for s in grid_jobs_status(spec, e)}
    assert st["train-futuredet"].state == "running"
    subprocess.run(["scancel", st["train-futuredet"].job_id], check=True, timeout=60)
    states = wait_done(toml, e)
    print(f"scancel {st['train-futuredet'].job_id}: {states}; last checkpoint at step "
          f"{torch_position(ckpt)} of 48")
    assert {states[s] for s in ONLY} == {"cancelled"}  # the others after it: by Slurm
    assert not (e / "state" / "train-futuredet.json").exists()
    cancelled = (e / "slurm" / "logs" / f"train-futuredet-{st['train-futuredet'].job_id}.out")
    assert "fd: interrupted" in cancelled.read_text()  # SIGTERM: its step checkpointed
    code, err = run(["experiment", "run", toml, "--data", ws, "--out", e, *only, *SLURM],
                    capsys)
    assert code == 0, err
    print(err)
    states = wait_done(toml, e)
    logs = {p.name: p.read_text()[-300:] for p in (e / "slurm" / "logs").glob("*.out")
            if states.get(p.name.rsplit("-", 1)[0]) != "done"}
    assert {states[s] for s in ONLY} == {"done"}, (states, logs)
    log = max((e / "slurm" / "logs").glob("train-futuredet-*.out"),
              key=lambda p: int(p.stem.rsplit("-", 1)[1])).read_text()  # the last job's
    said = " ".join(ln.strip() for ln in log.replace("\r", "\n").splitlines()
                    if "epoch" not in ln and "copy-paste" not in ln)
    print("resubmitted job:", said)
    assert "(resuming)" in said and "trained: 48 steps" in said, said
    assert metrics(e) == metrics(ref)


@pytest.mark.slow
def test_train_stage_under_torchrun(toy, tmp_path):
    """The command a multi-GPU training job runs (`torchrun --nproc-per-node=2 -m fd.cli
    experiment run … --stage train-faf`) on the CPU (gloo): both processes train, rank 0
    alone records the stage (two writers of E/state/train-faf.json raced: 1 failure in 7
    tries before)."""
    from fd.executors import Launcher
    from fd.executors.stages import stage_argv
    from fd.experiment import load_experiment, prepare_grid

    ws, toml = toy
    e = tmp_path / "E"
    prepare_grid(load_experiment(toml), ws, e, max_steps=2)
    argv = Launcher().argv(stage_argv("train-faf", toml, ws, e, 2), nproc=2)
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=900, check=False,
                          env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr.count("train → ") == 2  # both processes trained
    assert proc.stderr.count("trained: 2 steps") == 1  # rank 0 read and recorded the run
    rec = __import__("json").loads((e / "state" / "train-faf.json").read_text())
    assert rec["steps"] == 2
    assert not list((e / "state").glob("*running*"))


EPOCHS = 500  # 12,000 steps: far more than a job trains in a minute (~8 steps/s here)
LONG = TINY.replace("epochs = 1, batch_size = 1", f"epochs = {EPOCHS}, batch_size = 1")
FRAMES = 24  # steps per epoch: an epoch long enough to signal a job in the middle of one


def train_log(e: Path, job_id: str) -> str:
    """The training job's log ("" before it has one), tqdm's carriage returns as lines."""
    path = e / "slurm" / "logs" / f"train-futuredet-{job_id}.out"
    return path.read_text().replace("\r", "\n") if path.exists() else ""


def training(e: Path, job_id: str) -> str | None:
    """The job's training log once it shows a progress line, else None."""
    log = train_log(e, job_id)
    return log if re.search(rf"\| *\d+/{FRAMES} ", log) else None


def positions(log: str) -> list[tuple[int, int]]:
    """(epoch, step in epoch) of each progress line of a training log, in order."""
    return [(int(e) - 1, int(k)) for e, k in
            re.findall(rf"epoch (\d+)/{EPOCHS}:.*?\| *(\d+)/{FRAMES} ", log)]


def first_position(log: str) -> tuple[int, int]:
    """The first progress line's position (tqdm's initial: where the training started)."""
    found = positions(log)
    assert found, log[-2000:]
    return found[0]


def last_global_step(log: str) -> int:
    """The global step of a training log's last progress line (-1: none yet)."""
    found = positions(log)
    return found[-1][0] * FRAMES + found[-1][1] if found else -1


def stage_pids(e: Path, stage: str) -> list[int]:
    """PIDs of the fd processes running `--stage STAGE` of grid E (read from /proc)."""
    want = {b"fd.cli", b"--stage", stage.encode(), str(e.resolve()).encode()}
    pids = []
    for d in Path("/proc").iterdir():
        try:
            argv = set((d / "cmdline").read_bytes().split(b"\0")) if d.name.isdigit() else set()
        except OSError:  # the process ended
            continue
        if want <= argv:
            pids.append(int(d.name))
    return pids


def say(capsys, text: str) -> None:
    """Print past capsys (which the runs read), to the test's output (-s)."""
    with capsys.disabled():
        print(text)


def wait_for(what, timeout_s: float = 300.0, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (got := what()):
            return got
        time.sleep(poll_s)
    raise AssertionError(f"not after {timeout_s} s: {what}")


@pytest.mark.slow
def test_slurm_signals_checkpoint_the_step_timeout_shows_and_resumes(slurm, tmp_path,  # noqa: F811
                                                                      capsys, one_thread):
    """`scancel --batch --signal=INT` in the middle of an epoch: the training checkpoints the
    step it was on (not its last epoch end), the job ends failed (fd's exit 130), and the
    rerun resumes from that very step. A real time limit (`--time 1`: Slurm's SIGTERM, SIGKILL KillWait = 10 s
    later): the job shows TIMEOUT, its training checkpointed further on, and the next run
    resubmits it and resumes from there. The time-limited training waits for its limit
    stopped (SIGSTOP, two steps past its resume point; slurmd sends SIGCONT before SIGTERM), so
    that the minute costs no CPU."""
    from fd.experiment import load_experiment
    from fd.experiment.run import position

    ws = make_toy_workspace(tmp_path / "toy", **dict(TOY, frames=FRAMES))
    toml = tmp_path / "long.toml"
    toml.write_text(LONG)
    spec = load_experiment(toml)
    e = tmp_path / "E"
    argv = ["experiment", "run", toml, "--data", ws, "--out", e, "--only", "futuredet",
            *SLURM]
    run_dir, ckpt = e / "runs" / "futuredet", e / "runs" / "futuredet" / "checkpoints" / "last.pt"

    def job(name: str = "train-futuredet"):
        return {s.name: s for s in grid_jobs_status(spec, e)}[name]

    code, err = run(argv, capsys)
    assert code == 0, err
    first = job().job_id
    began = wait_for(lambda: f"epoch 1/{EPOCHS}" in train_log(e, first) and time.monotonic())
    wait_for(ckpt.exists)  # epoch 1 done (step 24); a third into epoch 2, at any speed:
    time.sleep((time.monotonic() - began) / 3)
    subprocess.run(["scancel", "--batch", "--signal=INT", first], check=True, timeout=60)
    states = wait_done(toml, e)
    at_int = position(run_dir)
    say(capsys, f"scancel --batch --signal=INT {first}: {states}; checkpoint at {at_int}")
    assert states["train-futuredet"] == "failed" and states["report"] == "cancelled"
    assert "fd: interrupted" in train_log(e, first)
    assert at_int["step_in_epoch"] > 0 and at_int["global_step"] > FRAMES  # mid-epoch

    code, err = run([*argv, "--time", "1"], capsys)
    assert code == 0, err
    second = job().job_id
    # once it has trained two steps past its resume point, the training waits for the limit
    # stopped (SIGSTOP), not burning a core for a minute: at the limit slurmd sends SIGCONT,
    # then SIGTERM, as to any job (a stopped one could not checkpoint otherwise)
    wait_for(lambda: (log := training(e, second)) and "(resuming)" in log
             and last_global_step(log) >= at_int["global_step"] + 2)
    pids = stage_pids(e, "train-futuredet")
    assert len(pids) == 1, pids
    os.kill(pids[0], signal.SIGSTOP)
    states = wait_done(toml, e)
    at_limit = position(run_dir)
    st = job()
    say(capsys, f"job {second} (--time 1): {st}; checkpoint at {at_limit}")
    assert st.state == "timed out" and st.slurm.startswith("TIMEOUT"), st
    log = train_log(e, second)
    assert "(resuming)" in log and "fd: interrupted" in log  # SIGTERM: checkpointed, stopped
    assert first_position(log) == (at_int["epoch"], at_int["step_in_epoch"])
    assert at_limit["global_step"] > at_int["global_step"]
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "status", str(toml), "--out", str(e)])
    table = capsys.readouterr().out
    say(capsys, table)
    assert exc.value.code == 0
    assert f"| train-futuredet | {second} | timed out | TIMEOUT (TimeLimit) |" in table, table

    code, err = run(argv, capsys)  # no time limit now
    assert code == 0 and "train-futuredet: submitted job" in err, err
    third = job().job_id
    log = wait_for(lambda: training(e, third))
    assert "(resuming)" in log
    assert first_position(log) == (at_limit["epoch"], at_limit["step_in_epoch"])
    say(capsys, f"job {third}: resumed at {first_position(log)}")
    subprocess.run(["scancel", third], check=True, timeout=60)  # the rest: as the test above
    assert wait_done(toml, e)["train-futuredet"] == "cancelled"
