"""Executors of a job graph (one job per experiment stage, each one fd command):

    graph      Job, check_graph (dependency order), Launcher (python -m fd.cli / torchrun)
    resources  SlurmResources per job from an [executor.slurm] table and options
    slurm      sbatch scripts under E/slurm/, submission with afterok dependencies, status
    local      N jobs at once as subprocesses (GPU pinning, CPU threads divided)

docs/cluster.md ("Running a grid on a cluster") describes their use.
"""

from fd.executors.graph import Job, Launcher, blocked_by, check_graph
from fd.executors.local import LocalResult, check_jobs, run_local
from fd.executors.resources import SlurmResources, SlurmSpec, parse_slurm_table, with_options
from fd.executors.slurm import JobStatus, Submitted, render_script, status, submit

__all__ = ["Job", "JobStatus", "Launcher", "LocalResult", "SlurmResources", "SlurmSpec",
           "Submitted", "blocked_by", "check_graph", "check_jobs", "parse_slurm_table",
           "render_script", "run_local", "status", "submit", "with_options"]
