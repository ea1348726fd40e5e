"""A one-node Slurm cluster on this machine for tests: munged, slurmctld and slurmd started as
root from Debian's `slurm-wlm` and `munge` packages (`scripts/setup.sh --dev` installs them
when run as root), configured in a temporary folder (this machine's hostname, CPUs and memory
as `slurmd -C` reports them; free ports; no accounting), torn down afterwards.

    from slurm_cluster import SlurmCluster
    with SlurmCluster(folder) as cluster:      # raises ClusterUnavailable with the reason
        env = cluster.env                      # SLURM_CONF set: sbatch, squeue, scancel

The `slurm` fixture in tests/test_executors_slurm.py skips (with the reason, and a warning
so that it is seen without -rs) when the cluster cannot start. By hand:

    python tests/slurm_cluster.py /path/to/folder      # start, print SLURM_CONF; stop on
                                                       # Ctrl-C or SIGTERM
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Self

DAEMONS = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "scancel", "sinfo")
PARTITION = "debug"


class ClusterUnavailable(RuntimeError):
    """The cluster cannot start here (the message says why)."""


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _which(name: str) -> str | None:
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/usr/bin:/sbin")


def node_line() -> str:
    """`NodeName=… CPUs=… RealMemory=…` of this machine, from `slurmd -C`."""
    out = subprocess.run([_which("slurmd"), "-C"], check=False, capture_output=True, text=True, timeout=30)
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("NodeName=")), None)
    if line is None:
        raise ClusterUnavailable(f"slurmd -C printed no node line: {out.stderr.strip()}")
    return line


def slurm_conf(folder: Path, node: str, ports: tuple[int, int], munge_socket: Path) -> str:
    """The slurm.conf text of a one-node cluster whose files all live under `folder`."""
    host = node.split()[0].removeprefix("NodeName=")
    f = folder
    return "\n".join([
        "ClusterName=fdtest",
        f"SlurmctldHost={host}",
        "SlurmUser=root",
        "SlurmdUser=root",
        f"SlurmctldPort={ports[0]}",
        f"SlurmdPort={ports[1]}",
        "AuthType=auth/munge",
        "CredType=cred/munge",
        f"AuthInfo=socket={munge_socket}",
        f"StateSaveLocation={f}/state",
        f"SlurmdSpoolDir={f}/spool",
        f"SlurmctldPidFile={f}/slurmctld.pid",
        f"SlurmdPidFile={f}/slurmd.pid",
        f"SlurmctldLogFile={f}/log/slurmctld.log",
        f"SlurmdLogFile={f}/log/slurmd.log",
        "ProctrackType=proctrack/linuxproc",  # no cgroups in a container
        "TaskPlugin=task/none",
        "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_CPU_Memory",
        "DefMemPerCPU=1024",
        "SchedulerType=sched/backfill",
        "AccountingStorageType=accounting_storage/none",  # no slurmdbd: sacct is off
        "JobAcctGatherType=jobacct_gather/none",
        "JobCompType=jobcomp/filetxt",  # one line per finished job, for a reader of the logs
        f"JobCompLoc={f}/log/jobcomp.txt",
        "MpiDefault=none",
        "ReturnToService=2",
        "MinJobAge=3600",  # finished jobs stay visible to squeue --states=all for an hour
        "KillWait=10",
        f"{node} State=UNKNOWN",
        f"PartitionName={PARTITION} Nodes={host} Default=YES MaxTime=INFINITE State=UP",
        ""])


class SlurmCluster:
    """Context manager: a started one-node cluster under `folder` (module doc)."""

    def __init__(self, folder: Path, timeout_s: float = 60.0):
        self.folder = Path(folder).resolve()
        self.timeout_s = timeout_s
        self.conf = self.folder / "slurm.conf"
        self.env = dict(os.environ, SLURM_CONF=str(self.conf))
        self._munge_socket = self.folder / "munge" / "socket"
        self._started: list[str] = []

    def _check(self) -> None:
        if os.geteuid() != 0:
            raise ClusterUnavailable("not root: slurmctld / slurmd / munged run as root here")
        missing = [d for d in DAEMONS if _which(d) is None]
        if missing:
            raise ClusterUnavailable(f"{', '.join(missing)} not installed (apt-get install -y "
                                     "slurm-wlm munge, or scripts/setup.sh --dev as root)")

    def _run(self, *argv: str) -> None:
        r = subprocess.run(list(argv), check=False, capture_output=True, text=True, env=self.env,
                           timeout=60)
        if r.returncode != 0:
            raise ClusterUnavailable(f"{argv[0]} exited {r.returncode}: "
                                     f"{(r.stderr or r.stdout).strip()[-400:]}")

    def start(self) -> SlurmCluster:
        self._check()
        for sub in ("state", "spool", "log", "munge"):
            (self.folder / sub).mkdir(parents=True, exist_ok=True)
        munge = self.folder / "munge"
        munge.chmod(0o700)
        key = munge / "munge.key"
        key.write_bytes(os.urandom(1024))
        key.chmod(0o600)
        self._run(_which("munged"), "--force", f"--key-file={key}",
                  f"--socket={self._munge_socket}", f"--pid-file={munge}/munged.pid",
                  f"--log-file={munge}/munged.log", f"--seed-file={munge}/munged.seed")
        self._started.append("munged")
        self.conf.write_text(slurm_conf(self.folder, node_line(), tuple(_free_ports(2)),
                                        self._munge_socket))
        self._run(_which("slurmctld"), "-f", str(self.conf))
        self._started.append("slurmctld")
        self._run(_which("slurmd"), "-f", str(self.conf))
        self._started.append("slurmd")
        self._wait_idle()
        return self

    def _wait_idle(self) -> None:
        deadline = time.monotonic() + self.timeout_s
        state = ""
        while time.monotonic() < deadline:
            r = subprocess.run(["sinfo", "-h", "-o", "%T"], check=False, capture_output=True, text=True,
                               env=self.env, timeout=30)
            state = (r.stdout or r.stderr).strip()
            if r.returncode == 0 and state == "idle":
                return
            time.sleep(0.5)
        log = self.folder / "log" / "slurmctld.log"
        tail = log.read_text().splitlines()[-3:] if log.is_file() else []
        raise ClusterUnavailable(f"the node is not idle after {self.timeout_s:.0f} s "
                                 f"(sinfo: {state!r}; slurmctld.log: {' | '.join(tail)})")

    def queue(self) -> str:
        """`squeue --states=all` of every job (id, name, state, dependency, reason)."""
        return subprocess.run(["squeue", "--states=all", "-o", "%.6i %.28j %.10T %.30E %r"],
                              check=False, capture_output=True, text=True, env=self.env,
                              timeout=30).stdout

    def job_ids(self) -> set[str]:
        """The ids of every job Slurm lists (any state): a submission adds one. (The states
        are no such check: a job of an earlier test may end meanwhile.)"""
        r = subprocess.run(["squeue", "--states=all", "-h", "-o", "%i"], check=True,
                           capture_output=True, text=True, env=self.env, timeout=30)
        return set(r.stdout.split())

    def stop(self) -> None:
        if "slurmctld" in self._started:
            subprocess.run(["scancel", "--user=root"], env=self.env, check=False, capture_output=True,
                           timeout=30)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                r = subprocess.run(["squeue", "-h", "-o", "%i"], check=False, capture_output=True,
                                   text=True, env=self.env, timeout=30)
                if r.returncode != 0 or not r.stdout.strip():
                    break
                time.sleep(0.5)
        for daemon in ("slurmd", "slurmctld"):
            pid_file = self.folder / f"{daemon}.pid"
            if daemon in self._started and pid_file.is_file():
                _terminate(int(pid_file.read_text().split()[0]))
        if "munged" in self._started:
            subprocess.run([_which("munged"), "--stop", f"--socket={self._munge_socket}"],
                           check=False, capture_output=True, timeout=30)
        self._started.clear()

    def __enter__(self) -> Self:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()


def _terminate(pid: int, wait_s: float = 15.0) -> None:
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    os.kill(pid, signal.SIGKILL)


def _exit(signum: int, _frame: object) -> None:
    sys.exit(0)  # unwinds the `with`: the cluster is stopped


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _exit)
    signal.signal(signal.SIGINT, _exit)  # also when started in the background (`&`)
    with SlurmCluster(Path(sys.argv[1])) as c:
        print(f"export SLURM_CONF={c.conf}", flush=True)
        while True:
            signal.pause()
