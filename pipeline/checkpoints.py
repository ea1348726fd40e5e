"""Run folders of the learned methods (`futuredet`, `trajectron`): torch checkpoints loaded
with `weights_only=True`, the training position they hold, and the train_log kept in step
with them. One set of rules for every model, so `fd train --resume` and `fd infer` fail and
resume alike.

Write order: the train_log first, then the checkpoint (`write_run_state`), so a kill between
the two leaves a log ahead of its checkpoint, whose extra rows `resumed_log_rows` drops.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import torch
import torch.distributed as dist

from pipeline.errors import FdInputError
from pipeline.io import (
    check_writable_dir,
    read_table,
    to_jsonable,
    write_bytes_atomic,
    write_json_atomic,
    write_parquet_atomic,
)
from pipeline.schemas import TRAIN_LOG

CONFIG_FILE = "config.json"  # RUN/config.json: the resolved config (its `method` names the model)
CHECKPOINT = "checkpoints/last.pt"
TRAIN_LOG_FILE = "train_log.parquet"
POSITION_KEYS = ("epoch", "step_in_epoch", "global_step")


def resolve_device(device: str | None) -> torch.device:
    """None → cuda if available, else cpu; "cuda…" without CUDA → FdInputError."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise FdInputError(f"--device {device!r}: not a device (cpu, cuda, cuda:N)") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FdInputError("--device cuda requested but CUDA is not available")
    return dev


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's CPU threads = n for the block (0: unchanged), then as they were: a training
    called from Python leaves the process's thread count as it found it."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def first_line(exc: BaseException) -> str:
    """`Type: first non-empty line of the message` (torch's errors span many lines)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


class StopRequest:
    """Ctrl-C (SIGINT) or SIGTERM during training: the first sets `hit` (the loop finishes its
    step, checkpoints and returns interrupted); a second SIGINT raises KeyboardInterrupt at
    once, a second SIGTERM changes nothing (Slurm's `scancel` and time limit send SIGTERM to
    every process of a job, fd's job script passes it on too: docs/cluster.md). `install`
    takes over both in the main thread only; `restore` gives the previous handlers back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.hit = False
        self._old: dict = {}

    @classmethod
    def install(cls) -> StopRequest:
        req = cls()
        if threading.current_thread() is threading.main_thread():
            req._old = {s: signal.signal(s, req._on_signal) for s in cls.SIGNALS}
        return req

    def _on_signal(self, signum, frame) -> None:
        if self.hit and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.hit = True

    def restore(self) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}


def training_config(cfg, run: Path, resume: bool, read_run_config: Callable[[Path], Any]):
    """The config a training run in folder `run` uses: with `resume`, the run's own
    (`read_run_config(RUN/config.json)`; a different `cfg` given too is an error); else `cfg`,
    and the folder must not hold a run yet. Raises FdInputError."""
    ckpt_path, cfg_path = Path(run) / CHECKPOINT, Path(run) / CONFIG_FILE
    if resume:
        if not ckpt_path.exists():
            raise FdInputError(f"--resume: no checkpoint at {ckpt_path}")
        saved = read_run_config(cfg_path)
        if cfg is not None and to_jsonable(cfg) != to_jsonable(saved):
            raise FdInputError(f"--resume: the given config differs from {cfg_path}; resume "
                               "without --config/--set or start a new run folder")
        return saved
    if ckpt_path.exists():
        raise FdInputError(f"{run} already holds a run; pass --resume to continue it or choose "
                           "another --out")
    if cfg is None:
        raise FdInputError("no config given")
    return cfg


def write_run_state(checkpoint: Path, log: Path, log_rows: list[dict], model, optimizer,
                    scheduler, position: dict, config: dict) -> None:
    """The train_log (TRAIN_LOG rows), then the checkpoint (model, optimizer, scheduler state,
    training `position`, the run's `config` as JSON text), each written atomically."""
    write_parquet_atomic(pa.Table.from_pylist(log_rows, schema=TRAIN_LOG), log)
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "position": position,
                "config": json.dumps(config, sort_keys=True)}, buf)
    write_bytes_atomic(buf.getvalue(), checkpoint)


def load_checkpoint(path: Path, device: torch.device) -> dict:
    """torch.load(weights_only=True) of a checkpoint; a missing, truncated or corrupt file
    (torch raises RuntimeError, EOFError, UnpicklingError, …) → FdInputError naming it. An
    OSError of the system (not the file's content) passes through."""
    if not Path(path).is_file():
        raise FdInputError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except OSError:
        raise
    except Exception as exc:
        raise FdInputError(f"cannot read checkpoint {path}: {first_line(exc)}") from exc
    if not isinstance(state, dict) or "model" not in state:
        raise FdInputError(f"checkpoint {path} holds no model state")
    return state


def load_state(load, state: dict, key: str, path: Path) -> None:
    """`load(state[key])` (a module's / optimizer's load_state_dict); a missing or mismatched
    entry → FdInputError naming the checkpoint."""
    try:
        load(state[key])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise FdInputError(f"checkpoint {path} does not fit this model ({key}): "
                           f"{first_line(exc)}") from exc


def training_position(state: dict, path: Path) -> dict[str, int]:
    """{epoch, step_in_epoch, global_step} of a loaded checkpoint → FdInputError if absent."""
    try:
        return {k: int(state["position"][k]) for k in POSITION_KEYS}
    except (KeyError, TypeError, ValueError) as exc:
        raise FdInputError(f"checkpoint {path} holds no training position") from exc


def resumed_log_rows(log: Path, global_step: int) -> list[dict]:
    """The train_log rows a resume keeps: those up to the checkpoint's step (later ones are
    redone); [] when there is no log yet."""
    if not Path(log).exists():
        return []
    return [r for r in read_table(log, "train log").to_pylist() if r["step"] <= global_step]


def resume_state(run: Path, device: torch.device, model, optimizer,
                 scheduler) -> tuple[dict[str, int], list[dict]]:
    """Load RUN/checkpoints/last.pt into `model`, `optimizer` and `scheduler`; return its
    training position and the train_log rows up to it. Raises FdInputError naming the file."""
    ckpt = Path(run) / CHECKPOINT
    state = load_checkpoint(ckpt, device)
    load_state(model.load_state_dict, state, "model", ckpt)
    load_state(optimizer.load_state_dict, state, "optimizer", ckpt)
    load_state(scheduler.load_state_dict, state, "scheduler", ckpt)
    position = training_position(state, ckpt)
    return position, resumed_log_rows(Path(run) / TRAIN_LOG_FILE, position["global_step"])


class RunState:
    """A training loop's bookkeeping: the position, the train_log rows (stamped with it and the
    wall seconds since construction), the optimizer step that advances it, and the checkpoint
    that writes both (rank 0 only; every rank then waits at a barrier when distributed)."""

    def __init__(self, run: Path, model, optimizer, scheduler, config: dict[str, Any], *,
                 position: dict[str, int] | None = None, rows: list[dict] | None = None,
                 main: bool = True, world: int = 1) -> None:
        self.run, self.model, self.optimizer, self.scheduler = Path(run), model, optimizer, scheduler
        self.config, self.main, self.world = config, main, world
        self.position = dict(position) if position else dict.fromkeys(POSITION_KEYS, 0)
        self.rows = list(rows or [])
        self.t_start = time.perf_counter()

    def log(self, split: str, metric: str, value: float | None, note: str | None = None) -> None:
        self.rows.append({"epoch": self.position["epoch"], "step": self.position["global_step"],
                          "split": split, "metric": metric,
                          "value": None if value is None else float(value), "note": note,
                          "wall_s": time.perf_counter() - self.t_start})

    def step(self, loss: torch.Tensor, grad_clip: float) -> None:
        """Backward, clip the gradient norm to `grad_clip`, optimizer and scheduler step; the
        position moves one step on."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.position["step_in_epoch"] += 1
        self.position["global_step"] += 1

    def log_step(self, parts: dict[str, float], every: int) -> None:
        """The step's loss parts and learning rate: every `every` steps and an epoch's first."""
        if self.position["global_step"] % every == 0 or self.position["step_in_epoch"] == 1:
            for k, v in parts.items():
                self.log("train", k, v)
            self.log("train", "lr", self.scheduler.get_last_lr()[0])

    def end_epoch(self) -> None:
        self.position["epoch"] += 1
        self.position["step_in_epoch"] = 0

    def checkpoint(self) -> None:
        if self.main:
            write_run_state(self.run / CHECKPOINT, self.run / TRAIN_LOG_FILE, self.rows,
                            self.model, self.optimizer, self.scheduler, dict(self.position),
                            self.config)
        if self.world > 1:
            dist.barrier()


def dist_info() -> tuple[int, int]:
    """(rank, world size) of this process: (0, 1) outside a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(device: torch.device) -> tuple[torch.device, int, int]:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA).
    Returns (this rank's device: cuda:LOCAL_RANK on CUDA, rank, world size)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    rank, world = dist_info()
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    return device, rank, world


def start_run(out: Path, record: dict[str, Any], resume: bool) -> None:
    """Rank 0's start of a training run: `out`/checkpoints writable, and (a new run) the
    resolved config `record` written as `out`/config.json before the first step."""
    check_writable_dir(out / "checkpoints")
    if not resume:
        write_json_atomic(record, out / CONFIG_FILE)
