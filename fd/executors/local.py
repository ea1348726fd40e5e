"""The local executor: up to N jobs of a graph at once on this machine, each a subprocess
running its one fd command, started as soon as the jobs it needs have finished.

With GPUs (`CUDA_VISIBLE_DEVICES` if set, else every GPU torch sees) each job runs pinned to
a GPU of its own (`CUDA_VISIBLE_DEVICES=<one>`; at most as many jobs at once as GPUs); on a
CPU the cores are divided, `OMP_NUM_THREADS` = cores // N for each job (unless the
environment sets it: torch's results depend on its thread count, so a fixed count gives the
same numbers for every N). A job's stdout and stderr go to `E/local/logs/<job>.log`. A
failed job stops only the jobs that need it; the others run on. Ctrl-C passes SIGINT to the
running jobs (a training checkpoints), waits for them and stops.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fd.executors.graph import DEFAULT_LAUNCHER, Job, Launcher, blocked_by, check_graph
from pipeline.errors import FdInputError

FOLDER = "local"
JOBS_MAX = 256
POLL_S = 0.05


@dataclass(frozen=True)
class LocalResult:
    """Per job: done (ran now or before), failed (exit status ≠ 0), skipped (a job it
    needs failed). `wall_s`: the run's seconds."""

    states: dict[str, str]
    wall_s: float

    @property
    def failed(self) -> list[str]:
        return [n for n, s in self.states.items() if s == "failed"]


def check_jobs(n: int) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= JOBS_MAX:
        raise FdInputError(f"--jobs: expected an integer in 1..{JOBS_MAX}, got {n!r}")
    return n


def visible_gpus() -> list[str]:
    """The GPUs a job may be pinned to: `CUDA_VISIBLE_DEVICES`'s entries when set, else
    0 … torch.cuda.device_count() − 1 (none without CUDA)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [g.strip() for g in env.split(",") if g.strip() and g.strip() != "-1"]
    import torch

    return [str(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() \
        else []


def job_env(n: int, gpu: str | None, cores: int, base: dict[str, str]) -> dict[str, str]:
    """The environment of one of `n` jobs at once: pinned to `gpu`; its share of `cores` as
    OMP_NUM_THREADS unless `base` sets that (a run's numbers depend on torch's thread count:
    the user's fixed count keeps them independent of N)."""
    threads = base.get("OMP_NUM_THREADS") or str(max(1, cores // n))
    env = dict(base, OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = gpu
    return env


def run_local(jobs: Sequence[Job], n: int, out: Path, *, launcher: Launcher = DEFAULT_LAUNCHER,
              gpus: Sequence[str] | None = None, cores: int | None = None,
              echo: Callable[[str], None] = print) -> LocalResult:
    """Run the graph's jobs that are not done, `n` at once (module doc). Returns their states;
    raises KeyboardInterrupt after stopping the running jobs on Ctrl-C."""
    check_jobs(n)
    jobs = check_graph(jobs)
    gpus = list(visible_gpus() if gpus is None else gpus)
    cores = cores or len(os.sched_getaffinity(0))
    width = min(n, len(gpus)) if gpus else n
    logs = Path(out) / FOLDER / "logs"
    states = {j.name: "done" for j in jobs if j.done}
    waiting = [j for j in jobs if not j.done]
    running: dict[str, tuple[subprocess.Popen, str | None, float]] = {}
    free = list(gpus)
    t0 = time.monotonic()
    if waiting:
        logs.mkdir(parents=True, exist_ok=True)
    try:
        while waiting or running:
            for name, (proc, gpu, start) in list(running.items()):
                code = proc.poll()
                if code is None:
                    continue
                del running[name]
                if gpu is not None:
                    free.append(gpu)
                if code == 0:
                    states[name] = "done"
                    echo(f"  done {name} ({time.monotonic() - start:.1f} s)")
                else:
                    states[name] = "failed"
                    echo(f"  FAILED {name} (exit {code}): {_last_line(logs / f'{name}.log')}"
                         f" — log {logs / f'{name}.log'}")
            failed = {k for k, s in states.items() if s in ("failed", "skipped")}
            for name in blocked_by(jobs, failed) & {j.name for j in waiting}:
                states[name] = "skipped"
                echo(f"  skipped {name}: a job it needs failed")
            waiting = [j for j in waiting if j.name not in states]
            for j in [j for j in waiting if all(states.get(d) == "done" for d in j.needs)]:
                if len(running) >= width:
                    break
                gpu = free.pop(0) if gpus else None
                env = job_env(width, gpu, cores, dict(os.environ))
                with open(logs / f"{j.name}.log", "wb") as log:  # the child holds its copy
                    proc = subprocess.Popen(launcher.argv(j.argv), stdout=log,
                                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=env)
                running[j.name] = (proc, gpu, time.monotonic())
                waiting.remove(j)
                echo(f"  start {j.name}" + (f" on GPU {gpu}" if gpu is not None else
                                            f" ({env['OMP_NUM_THREADS']} thread(s))"))
            if running:
                time.sleep(POLL_S)
            elif waiting:  # nothing runs and nothing can start: a need is neither done nor run
                raise FdInputError(f"job {waiting[0].name}: its needs never finished")
    except KeyboardInterrupt:
        _stop(running)
        raise
    return LocalResult(states, time.monotonic() - t0)


def _stop(running: dict) -> None:
    """SIGINT to every running job, a minute to stop, then SIGKILL."""
    for proc, *_ in running.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 60
    for proc, *_ in running.values():
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][-200:] if lines else "(no output)"
