"""fd.executors.slurm on a real one-node Slurm (tests/slurm_cluster.py; skipped with the
reason where it cannot start): a job graph (tests/fake_stage.py jobs) submitted with afterok
dependencies runs in order; a failed job shows failed, what needs it is cancelled by Slurm,
the other jobs finish, and the next submission resubmits exactly the failed and cancelled
ones; `scancel` of a running job, then a rerun; a rerun while jobs are queued submits
nothing; an unknown partition is Slurm's own refusal, with nothing submitted or written.
Without a cluster: a job that ends between status's two reads (squeue, then the stage
records) is done, not failed; the job script passes SIGTERM / SIGINT on once and returns
fd's exit status; training's stop request takes SIGTERM twice as one request."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import warnings
from pathlib import Path

import pytest
from slurm_cluster import ClusterUnavailable, SlurmCluster
from test_executors import FAKE, TESTS, result, stage

from fd.executors import (
    Job,
    Launcher,
    SlurmResources,
    parse_slurm_table,
    render_script,
    status,
    submit,
)
from fd.executors import slurm as executor
from pipeline.checkpoints import StopRequest
from pipeline.errors import FdInputError
from pipeline.io import write_json_atomic

SPEC = parse_slurm_table({"cpus": 1, "mem": "200M"})


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A started one-node cluster, SLURM_CONF and tests/ on PYTHONPATH set for the module."""
    try:
        cluster = SlurmCluster(tmp_path_factory.mktemp("slurm")).start()
    except ClusterUnavailable as exc:
        warnings.warn(f"Slurm tests skipped: {exc}", stacklevel=1)
        pytest.skip(f"no Slurm cluster: {exc}")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SLURM_CONF", str(cluster.conf))
        mp.setenv("PYTHONPATH", os.pathsep.join(
            [str(TESTS), str(TESTS.parent), os.environ.get("PYTHONPATH", "")]))
        yield cluster
    cluster.stop()


def wait_idle(jobs_fn, out: Path, timeout_s: float = 300.0) -> list:
    """Poll `status(jobs_fn, out)` until no job is pending or running."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = status(jobs_fn, out)
        if not any(s.queued for s in st):
            return st
        time.sleep(0.5)
    raise AssertionError(f"jobs still queued after {timeout_s} s: {st}")


def states(st) -> dict[str, str]:
    return {s.name: s.state for s in st}


def test_chain_runs_in_dependency_order(slurm, tmp_path):
    d = tmp_path

    def jobs():
        return [stage(d, "a", sleep=1), stage(d, "b", "a"), stage(d, "c", "b"),
                stage(d, "solo")]

    lines: list[str] = []
    sub = submit(jobs(), SPEC, d / "E", title="chain", launcher=FAKE, echo=lines.append)
    assert list(sub.submitted) == ["a", "b", "c", "solo"] and not sub.queued
    queue = slurm.queue()
    print(queue)
    ida, idb = sub.submitted["a"], sub.submitted["b"]
    assert f"afterok:{ida}" in queue and f"afterok:{idb}" in queue
    rec = json.loads((d / "E" / "slurm" / "jobs.json").read_text())["jobs"]
    assert rec["c"]["after"] == [idb] and rec["a"]["after"] == []
    assert (d / "E" / "slurm" / "b.sbatch").read_text().startswith("#!/bin/bash")
    st = wait_idle(jobs, d / "E")
    assert states(st) == {"a": "done", "b": "done", "c": "done", "solo": "done"}
    assert result(d, "c")["read"] == ["b"] and result(d, "b")["read"] == ["a"]
    assert result(d, "b")["start"] >= result(d, "a")["end"]
    assert result(d, "a")["omp"] == "1"
    assert (d / "E" / "slurm" / "logs" / f"a-{ida}.out").read_text().strip() \
        .endswith(f"wrote {d / 'a.json'}")
    again = submit(jobs(), SPEC, d / "E", title="chain", launcher=FAKE, echo=lines.append)
    assert not again.submitted and not again.queued  # all done: nothing submitted


def test_failed_job_others_finish_rerun_resubmits_it(slurm, tmp_path):
    d = tmp_path
    bad = {"fail": True}

    def jobs():
        return [stage(d, "bad", **bad), stage(d, "after-bad", "bad"), stage(d, "ok"),
                stage(d, "after-ok", "ok")]

    sub = submit(jobs(), SPEC, d / "E", title="fail", launcher=FAKE, echo=lambda m: None)
    st = {s.name: s for s in wait_idle(jobs, d / "E")}
    assert st["bad"].state == "failed" and st["bad"].slurm.startswith("FAILED")
    assert st["after-bad"].state == "cancelled"  # Slurm: its dependency can never be met
    assert st["ok"].state == st["after-ok"].state == "done"
    bad.clear()  # the bad setting fixed
    again = submit(jobs(), SPEC, d / "E", title="fail", launcher=FAKE, echo=lambda m: None)
    assert list(again.submitted) == ["bad", "after-bad"]
    assert again.submitted["bad"] != sub.submitted["bad"]
    assert states(wait_idle(jobs, d / "E")) == dict.fromkeys(
        ["bad", "after-bad", "ok", "after-ok"], "done")


def test_cancelled_running_job_is_resubmitted_and_queued_jobs_are_not(slurm, tmp_path):
    d = tmp_path

    def jobs():
        return [stage(d, "long", sleep=120), stage(d, "next", "long")]

    sub = submit(jobs(), SPEC, d / "E", title="cancel", launcher=FAKE, echo=lambda m: None)
    deadline = time.monotonic() + 120
    while not (d / "long.started").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert states(status(jobs(), d / "E")) == {"long": "running", "next": "pending"}
    twice = submit(jobs(), SPEC, d / "E", title="cancel", launcher=FAKE, echo=lambda m: None)
    assert not twice.submitted and twice.queued == sub.submitted  # queued: not submitted
    subprocess.run(["scancel", sub.submitted["long"]], check=True, timeout=60)
    st = states(wait_idle(jobs, d / "E"))
    assert st == {"long": "cancelled", "next": "cancelled"}
    assert not (d / "long.json").exists()
    (d / "long.started").unlink()
    # the rerun: the same jobs again, short this time
    again = submit([stage(d, "long"), stage(d, "next", "long")], SPEC, d / "E",
                   title="cancel", launcher=FAKE, echo=lambda m: None)
    assert list(again.submitted) == ["long", "next"]
    assert states(wait_idle(lambda: [stage(d, "long"), stage(d, "next", "long")],
                            d / "E")) == {"long": "done", "next": "done"}


def test_unknown_partition_is_slurms_refusal_nothing_submitted(slurm, tmp_path):
    d = tmp_path
    before = slurm.job_ids()
    spec = parse_slurm_table({"partition": "nope"})
    with pytest.raises(FdInputError, match="^sbatch refused job a: invalid partition "
                                           "specified: nope$"):
        submit([stage(d, "a")], spec, d / "E", title="p", launcher=FAKE)
    assert not (d / "E").exists()
    assert slurm.job_ids() == before
    gpus = parse_slurm_table({"gpus": 2})  # this node has none
    with pytest.raises(FdInputError, match="sbatch refused job a: "):
        submit([stage(d, "a", kind="train")], gpus, d / "E", title="p", launcher=FAKE)
    assert not (d / "E").exists()


def test_job_ending_between_the_records_and_squeue_is_done_not_failed(tmp_path, monkeypatch):
    """The cancel-and-resume flake (1 run in 5): status read the stage records, the last job
    wrote its record and ended, then squeue said COMPLETED: "failed" (COMPLETED, not done)
    while nothing was queued any more. Planned again after squeue answered, it is done."""
    d = tmp_path
    write_json_atomic({"jobs": {"a": {"job_id": "7"}}}, d / "E" / "slurm" / "jobs.json")

    def squeue_as_a_ends() -> dict[str, tuple[str, str]]:  # the job ends while squeue runs
        (d / "a.json").write_text(json.dumps({"text": "a"}))
        return {"7": ("COMPLETED", "None")}

    monkeypatch.setattr(executor, "queue_states", squeue_as_a_ends)
    monkeypatch.setattr(executor, "check_tools", lambda: None)  # runs without Slurm too
    assert states(status(lambda: [stage(d, "a")], d / "E")) == {"a": "done"}
    (d / "a.json").unlink()
    assert states(status([stage(d, "a")], d / "E")) == {"a": "failed"}  # planned before
    (d / "a.json").unlink()
    lines: list[str] = []
    sub = submit(lambda: [stage(d, "a")], SPEC, d / "E", title="race", launcher=FAKE,
                 echo=lines.append)  # no sbatch is run: nothing is left to submit
    assert not sub.submitted and not sub.queued and not lines


SIGNALLED = '''
import signal, sys, time
from pathlib import Path
log = Path(sys.argv[1])
def on(sig, frame):
    log.write_text(log.read_text() + signal.Signals(sig).name + "\\n")
    time.sleep(0.3)  # the checkpoint
    sys.exit(130)    # fd: interrupted
for s in (signal.SIGINT, signal.SIGTERM):
    signal.signal(s, on)
Path(sys.argv[2]).write_text("up")
time.sleep(60)
'''


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_script_passes_a_signal_on_once_and_returns_fds_status(tmp_path, sig):
    """The job script gets SIGTERM (scancel, a time limit) or SIGINT (scancel --batch
    --signal=INT): fd gets that signal once, and the job's status is fd's (130), not the
    shell's 128 + signal."""
    (tmp_path / "signalled.py").write_text(SIGNALLED)
    log, up = tmp_path / "signals.log", tmp_path / "up"
    log.write_text("")
    job = Job("train-x", (str(log), str(up)), kind="train")
    script = tmp_path / "job.sbatch"
    script.write_text(render_script(job, SlurmResources(), Launcher(module="signalled"),
                                    folder=tmp_path, cwd=tmp_path, title="t"))
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    # a shell started by Slurm has the default handlers (a test run in the background not)
    proc = subprocess.Popen(["bash", str(script)], env=env, preexec_fn=lambda: [  # noqa: PLW1509
        signal.signal(s, signal.SIG_DFL) for s in (signal.SIGINT, signal.SIGTERM)])
    deadline = time.monotonic() + 60
    while not up.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(sig)
    assert proc.wait(timeout=60) == 130
    assert log.read_text().split() == [sig.name]


def test_stop_request_sigterm_twice_stops_once_sigint_twice_aborts():
    """Training's stop request: SIGTERM (Slurm sends it to every process of a job, and the
    job script passes it on: twice) asks once and never aborts; a second SIGINT aborts."""
    before = {s: signal.getsignal(s) for s in StopRequest.SIGNALS}
    req = StopRequest.install()
    try:
        signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGTERM)
        assert req.hit
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    finally:
        req.restore()
    assert {s: signal.getsignal(s) for s in StopRequest.SIGNALS} == before
