"""The Slurm executor: a job graph → one `sbatch` script per job under `E/slurm/`, submitted
with `--dependency=afterok:…` on the jobs it needs; status from `squeue`; a rerun submits
only what is neither done nor queued.

    E/slurm/<job>.sbatch            the script of a job (plain bash + #SBATCH lines: read,
                                    edit, `sbatch` it by hand)
    E/slurm/logs/<job>-<id>.out     its stdout + stderr
    E/slurm/jobs.json               the job id last submitted for each job (written under an
                                    fcntl lock on E/slurm/.lock, atomically)

No accounting database is needed: a job's state is `squeue --states=all`'s while Slurm
remembers it (MinJobAge) and, once forgotten, "done" if the stage's outputs say so, else
"failed". A job whose dependency failed is cancelled by Slurm (`--kill-on-invalid-dep`).
Signals: `scancel` and a time limit send SIGTERM to every process of the job (SIGKILL
KillWait seconds later); `scancel --batch --signal=INT` sends SIGINT to the script alone.
The script passes either on to the fd command unchanged; a training takes both as a stop
request (`pipeline.checkpoints.StopRequest`): it finishes its step, checkpoints and exits, so
the resubmitted job resumes from that step.
"""

from __future__ import annotations

import fcntl
import shlex
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from fd.executors.graph import DEFAULT_LAUNCHER, Job, Launcher, check_graph
from fd.executors.resources import SlurmResources, SlurmSpec
from pipeline.errors import FdInputError
from pipeline.io import read_json, write_bytes_atomic, write_json_atomic

FOLDER = "slurm"
RECORD = "jobs.json"
QUEUED = {"PENDING", "CONFIGURING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED",
          "RESV_DEL_HOLD", "SPECIAL_EXIT"}
RUNNING = {"RUNNING", "COMPLETING", "SIGNALING", "STAGE_OUT", "RESIZING", "SUSPENDED",
           "STOPPED"}
TIMED_OUT = {"TIMEOUT"}
CANCELLED = {"CANCELLED", "PREEMPTED", "REVOKED"}
NEVER = "DependencyNeverSatisfied"  # pending forever: a job it needs failed


@dataclass(frozen=True)
class JobStatus:
    """A job's state: done / pending / running / failed / timed out / cancelled / not
    submitted; `job_id` the last submitted (None: never); `slurm` Slurm's state (reason)."""

    name: str
    state: str
    job_id: str | None = None
    slurm: str | None = None

    @property
    def queued(self) -> bool:
        return self.state in ("pending", "running")


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise FdInputError(f"--executor slurm: `{name}` not found on PATH (no Slurm client "
                           "here; run on the cluster's login node, or use --executor local)")
    return path


def _slurm_error(stderr: str, stdout: str = "") -> str:
    """Slurm's own refusal on one line: its `error:` lines joined, else its last line."""
    lines = [ln.strip() for ln in (stderr + "\n" + stdout).splitlines() if ln.strip()]
    errors = [ln.split("error:", 1)[1].strip() for ln in lines if "error:" in ln]
    return "; ".join(errors) if errors else (lines or ["no message"])[-1]


def render_script(job: Job, res: SlurmResources, launcher: Launcher, *, folder: Path,
                  cwd: Path, title: str) -> str:
    """The sbatch script of `job` (module doc): #SBATCH lines from `res`, then the one fd
    command (under torchrun for a train job on > 1 GPU), its signals passed on."""
    nproc = res.gpus if job.kind == "train" and res.gpus > 1 else 1
    cmd = shlex.join(launcher.argv(job.argv, nproc))
    head = [f"--job-name=fd-{title}-{job.name}",
            f"--output={folder / 'logs'}/{job.name}-%j.out",
            "--nodes=1", "--ntasks=1", f"--cpus-per-task={res.cpus}",
            "--kill-on-invalid-dep=yes"]
    head += [f"--partition={res.partition}"] if res.partition else []
    head += [f"--account={res.account}"] if res.account else []
    head += [f"--gres=gpu:{res.gpus}"] if res.gpus else []
    head += [f"--mem={res.mem}"] if res.mem else []
    head += [f"--time={res.time}"] if res.time else []
    lines = ["#!/bin/bash",
             f"# fd experiment {title}: job {job.name}"
             + (f" ({job.kind}{', ' + job.family if job.family else ''})" if job.kind else ""),
             "# Written by `fd experiment run --executor slurm`, which submits it with",
             "# --dependency=afterok:<the jobs it needs>. Edit it freely; by hand:",
             f"#   sbatch [--dependency=afterok:ID] {folder / (job.name + '.sbatch')}",
             *(f"#SBATCH {h}" for h in (*head, *res.extra)),
             "set -u",
             f"cd {shlex.quote(str(cwd))}",
             f"export OMP_NUM_THREADS={max(1, res.cpus // nproc)}",
             "# SIGTERM (scancel, the time limit) and SIGINT (scancel --batch --signal=INT)",
             "# go on to fd unchanged: a training finishes its step, checkpoints and stops",
             "trap 'kill -TERM \"${child:-}\" 2>/dev/null' TERM",
             "trap 'kill -INT \"${child:-}\" 2>/dev/null' INT",
             f"{cmd} &",
             "child=$!",
             "wait \"$child\"",
             "while kill -0 \"$child\" 2>/dev/null; do wait \"$child\"; done  # woken by a signal",
             "wait \"$child\"; rc=$?  # fd's own exit status (bash keeps it)",
             "exit \"$rc\"", ""]
    return "\n".join(lines)


def _read_record(folder: Path) -> dict[str, dict]:
    path = folder / RECORD
    if not path.is_file():
        return {}
    rec = read_json(path, "Slurm job record")
    jobs = rec.get("jobs") if isinstance(rec, dict) else None
    return {k: v for k, v in jobs.items() if isinstance(v, dict)} if isinstance(jobs, dict) \
        else {}


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def queue_states() -> dict[str, tuple[str, str]]:
    """Job id → (Slurm state, reason) of this user's jobs Slurm still remembers."""
    r = subprocess.run([_tool("squeue"), "--me", "--states=all", "--noheader",
                        "--format=%i|%T|%r"], check=False, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise FdInputError(f"squeue failed: {_slurm_error(r.stderr, r.stdout)}")
    out = {}
    for line in r.stdout.splitlines():
        parts = line.strip().split("|")
        if len(parts) == 3:
            out[parts[0]] = (parts[1], parts[2])
    return out


def _state(job: Job, rec: dict | None, queue: dict[str, tuple[str, str]]) -> JobStatus:
    jid = str(rec["job_id"]) if rec and "job_id" in rec else None
    slurm, reason = queue.get(jid, (None, None)) if jid else (None, None)
    raw = None if slurm is None else slurm + (f" ({reason})" if reason not in (None, "None")
                                               else "")
    if job.done:
        state = "done"
    elif jid is None:
        state = "not submitted"
    elif slurm in QUEUED and reason != NEVER:
        state = "pending"
    elif slurm in RUNNING:
        state = "running"
    elif slurm in TIMED_OUT:
        state = "timed out"
    elif slurm in CANCELLED or reason == NEVER:
        state = "cancelled"
    else:  # FAILED, NODE_FAIL, OUT_OF_MEMORY, …; COMPLETED but not done; forgotten
        state = "failed"
    return JobStatus(job.name, state, jid, raw)


Graph = Sequence[Job] | Callable[[], Sequence[Job]]
"""A job graph, or a function planning it from E's stage records as they are now."""


def status(jobs: Graph, out: Path) -> list[JobStatus]:
    """Each job's JobStatus (module doc), in dependency order. Reads E and asks squeue (only
    when a job not done was ever submitted); writes nothing. Give `jobs` as a function: it is
    planned again after squeue answered, so a job that finished in between is done, not
    "failed" (Slurm's COMPLETED with the stage's record read before the job wrote it)."""
    plan = jobs if callable(jobs) else None
    graph = check_graph(plan() if plan else jobs)
    rec = _read_record(Path(out) / FOLDER)
    if not any(j.name in rec and not j.done for j in graph):
        return [_state(j, rec.get(j.name), {}) for j in graph]
    queue = queue_states()
    if plan:  # the records after squeue's snapshot: a stage Slurm saw end is seen done
        graph = check_graph(plan())
    return [_state(j, rec.get(j.name), queue) for j in graph]


def _sbatch(args: Sequence[str], stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([_tool("sbatch"), *args], input=stdin, check=False, capture_output=True,
                          text=True, timeout=120)


@dataclass(frozen=True)
class Submitted:
    """What a submission did: job → id newly submitted, job → id already queued."""

    submitted: dict[str, str]
    queued: dict[str, str]


def check_tools() -> None:
    """FdInputError (one line) unless sbatch and squeue are on PATH."""
    _tool("sbatch")
    _tool("squeue")


def _scripts(jobs: Sequence[Job], spec: SlurmSpec, out: Path, title: str, launcher: Launcher,
             cwd: Path | None) -> dict[str, str]:
    folder = Path(out).resolve() / FOLDER
    cwd = Path(cwd or Path.cwd()).resolve()
    return {j.name: render_script(j, spec.for_job(j), launcher, folder=folder, cwd=cwd,
                                  title=title) for j in jobs}


def check_requests(jobs: Graph, spec: SlurmSpec, out: Path, *, title: str,
                   launcher: Launcher = DEFAULT_LAUNCHER, cwd: Path | None = None) -> None:
    """Try each distinct request of the jobs to submit with `sbatch --test-only` (nothing is
    submitted or written): a refusal (unknown partition, too many GPUs, …) is Slurm's own
    message as FdInputError."""
    check_tools()
    graph = check_graph(jobs() if callable(jobs) else jobs)
    scripts = _scripts(graph, spec, out, title, launcher, cwd)
    todo = {s.name for s in status(jobs, out) if not s.queued and s.state != "done"}
    tried: set[SlurmResources] = set()
    for j in graph:
        res = spec.for_job(j)
        if j.name in todo and res not in tried:
            tried.add(res)
            r = _sbatch(["--test-only"], scripts[j.name])
            if r.returncode != 0:
                raise FdInputError(f"sbatch refused job {j.name}: "
                                   f"{_slurm_error(r.stderr, r.stdout)}")


def submit(jobs: Graph, spec: SlurmSpec, out: Path, *, title: str,
           launcher: Launcher = DEFAULT_LAUNCHER, cwd: Path | None = None,
           echo: Callable[[str], None] = print) -> Submitted:
    """Submit every job of the graph that is neither done nor queued (a failed, timed-out or
    cancelled one again), each after the jobs it needs, once `check_requests` passed (a
    refusal: FdInputError with nothing submitted or written). `jobs` as in `status` (a
    function: a job that finishes while this runs is not submitted again)."""
    graph = check_graph(jobs() if callable(jobs) else jobs)
    check_requests(jobs, spec, out, title=title, launcher=launcher, cwd=cwd)
    out = Path(out).resolve()
    folder = out / FOLDER
    scripts = _scripts(graph, spec, out, title, launcher, cwd)
    with _locked(folder):  # a concurrent submitter waits, then finds these jobs queued
        record = _read_record(folder)
        current = {s.name: s for s in status(jobs, out)}
        (folder / "logs").mkdir(exist_ok=True)
        ids: dict[str, str] = {}
        done = Submitted({}, {})
        for j in graph:
            s = current[j.name]
            if s.state == "done":
                continue
            if s.queued:
                ids[j.name] = done.queued[j.name] = str(s.job_id)
                echo(f"  {j.name}: job {s.job_id} {s.state}")
                continue
            if s.job_id is not None and s.slurm and NEVER in s.slurm:
                subprocess.run([_tool("scancel"), s.job_id], check=False, capture_output=True,
                               timeout=60)
            after = [ids[n] for n in j.needs if n in ids]
            path = write_bytes_atomic(scripts[j.name].encode(), folder / f"{j.name}.sbatch")
            args = ["--parsable"] + ([f"--dependency=afterok:{':'.join(after)}"]
                                     if after else []) + [str(path)]
            r = _sbatch(args)
            if r.returncode != 0:
                raise FdInputError(f"sbatch refused job {j.name}: "
                                   f"{_slurm_error(r.stderr, r.stdout)} ({len(done.submitted)}"
                                   " job(s) submitted before it; a rerun submits the rest)")
            jid = r.stdout.strip().split(";")[0]
            ids[j.name] = done.submitted[j.name] = jid
            record[j.name] = {"job_id": jid, "script": str(path.relative_to(out)),
                              "after": after, "submitted_utc": time.strftime(
                                  "%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            write_json_atomic({"jobs": record}, folder / RECORD)
            echo(f"  {j.name}: submitted job {jid}"
                 + (f" (after {', '.join(after)})" if after else ""))
    return done
