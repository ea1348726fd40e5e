"""Training of the Trajectron++-style forecaster on a workspace's ground-truth trajectories.

Run folder (the conventions of `fd train`):
    config.json            resolved Config (`config_to_json`, written before the first step)
    checkpoints/last.pt    model + optimizer + scheduler + position (every epoch, on Ctrl-C,
                           at max_steps); read back with torch.load(weights_only=True)
    train_log.parquet      long-form loss curve and per-epoch validation (TRAIN_LOG schema)

Data: `history.gt_agents` of `data.train_split` (all agents with a complete future; parked =
static cars dropped only with `data.drop_parked`). Exact resume: epoch e's order is a
permutation seeded by (seed, e) and the Gumbel noise of global step s is drawn from a
generator seeded by (seed, s), so a resumed run replays the remaining steps of an
uninterrupted one. Distributed (torchrun, `WORLD_SIZE` > 1): every optimizer step's batch is
split between the ranks (rank r takes rows r, r + world, …; DDP averages the gradients), and
rank 0 alone writes the run folder and validates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import torch

from pipeline.checkpoints import (
    RunState,
    StopRequest,
    init_distributed,
    resolve_device,
    resume_state,
    start_run,
    torch_threads,
    training_config,
)
from pipeline.errors import FdInputError
from pipeline.progress import progress_bar
from pipeline.workspace import Workspace
from trajectron.config import Config, HistoryVelocity, config_to_json
from trajectron.history import Agents, gt_agents
from trajectron.infer import (
    agent_tensors,
    read_run_config,
)
from trajectron.model import Trajectron


@dataclass(frozen=True)
class TrainResult:
    run: Path
    epochs_done: int
    global_step: int
    interrupted: bool
    last_loss: float
    train_agents: int
    val: dict = field(default_factory=dict)  # metric → value of the last validation
    agents_per_s: float = 0.0
    wall_s: float = 0.0


def epoch_order(n: int, epoch: int, seed: int, batch_size: int) -> np.ndarray:
    """(steps, batch_size) agent indices of one epoch: a (seed, epoch) permutation, the last
    batch filled by wrapping."""
    perm = np.random.default_rng([seed, epoch, 11]).permutation(n)
    steps = max(1, math.ceil(n / batch_size))
    return np.resize(perm, steps * batch_size).reshape(steps, batch_size)


def load_agents(ws: Workspace, cfg: Config, split: str) -> Agents:
    samples_split = ws.read("samples", columns=["split"]).column("split")
    if not pc.any(pc.equal(samples_split, split)).as_py():
        raise FdInputError(ws.missing_split(split, pc.unique(samples_split).to_pylist()))
    return gt_agents(ws.read("samples"), ws.read("gt_tracks"), ws.read("gt_boxes"), split,
                     drop_parked=cfg.data.drop_parked, radii=cfg.data.radii(),
                     history=cfg.data.history_steps,
                     past_velocity=cfg.data.history_velocity is HistoryVelocity.PAST)


def _step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))


@torch.no_grad()
def evaluate_agents(model: Trajectron, agents: Agents, cfg: Config, device: torch.device,
                    batch_size: int = 4096) -> dict[str, float]:
    """Validation on ground-truth agents: loss (fixed Gumbel seed), ADE / FDE (m) of the most
    likely mode and minADE / minFDE over the 5 most likely modes."""
    model.eval()
    n = len(agents)
    sums = dict.fromkeys(("loss", "nll", "kl", "ade_m", "fde_m", "min_ade5_m", "min_fde5_m"), 0.0)
    for lo in range(0, n, batch_size):
        idx = np.arange(lo, min(n, lo + batch_size))
        b = agent_tensors(agents.take(idx), device)
        _, parts = model.loss(b, _step_generator(cfg.train.seed, -1))
        out = model.forecast(b["hist"], b["hist_mask"], b["neigh"], b["cls"], 5,
                             b["fut"].shape[1])
        err = torch.linalg.norm(out["pos"] - b["fut"][:, None, :, :2], dim=-1)  # (B, K, T)
        w = idx.size
        for k in ("loss", "nll", "kl"):
            sums[k] += parts[k] * w
        sums["ade_m"] += float(err[:, 0].mean(-1).sum())
        sums["fde_m"] += float(err[:, 0, -1].sum())
        sums["min_ade5_m"] += float(err.mean(-1).min(1).values.sum())
        sums["min_fde5_m"] += float(err[..., -1].min(1).values.sum())
    model.train()
    return {k: v / max(n, 1) for k, v in sums.items()}


def train(cfg: Config | None, data: Path, out: Path, *, resume: bool = False,
          max_steps: int | None = None, device: str | None = None,
          progress: bool = True) -> TrainResult:
    """Train `cfg` on workspace `data` into run folder `out` (module doc).

    resume: continue out/checkpoints/last.pt with the run's saved config (cfg may be None; a
    different cfg is an FdInputError). max_steps: stop (with a checkpoint) after this many
    optimizer steps in total. Ctrl-C: the current step finishes, a checkpoint is written and
    the result says interrupted=True (a second Ctrl-C aborts at once)."""
    out = Path(out)
    dev = resolve_device(device)
    cfg = training_config(cfg, out, resume, read_run_config)
    cfg = cfg.validate()
    tc = cfg.train
    with torch_threads(tc.threads):
        return _fit(cfg, Path(data), out, dev, resume, max_steps, progress)


def _fit(cfg: Config, data: Path, out: Path, dev: torch.device, resume: bool,
         max_steps: int | None, progress: bool) -> TrainResult:
    tc = cfg.train
    ws = Workspace(data)
    ws.require_dataset()
    train_agents = load_agents(ws, cfg, cfg.data.train_split)
    if len(train_agents) == 0:
        raise FdInputError(f"split {cfg.data.train_split!r} has no agent with a complete future")
    splits = set(ws.read("samples", columns=["split"]).column("split").to_pylist())
    val_agents = load_agents(ws, cfg, cfg.data.val_split) \
        if cfg.data.val_split in splits and cfg.data.val_split != cfg.data.train_split else None
    dev, rank, world = init_distributed(dev)
    main = rank == 0
    if main:
        start_run(out, config_to_json(cfg), resume)

    torch.manual_seed(tc.seed)
    model = Trajectron(cfg).to(dev)
    n = len(train_agents)
    steps_per_epoch = epoch_order(n, 0, tc.seed, tc.batch_size).shape[0]
    total = tc.epochs * steps_per_epoch
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)

    def lr_factor(step: int) -> float:
        frac = min(step / max(total, 1), 1.0)
        return tc.lr_min_ratio + (1 - tc.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * frac))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor)
    position, log_rows = resume_state(out, dev, model, optimizer, scheduler) if resume \
        else (None, None)
    tensors = agent_tensors(train_agents, dev)
    net = model if world == 1 else torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[dev.index] if dev.type == "cuda" else None)

    run = RunState(out, model, optimizer, scheduler, config_to_json(cfg), position=position,
                   rows=log_rows, main=main, world=world)
    position, log = run.position, run.log
    step_time, seen = 0.0, 0
    last_loss, val_metrics, interrupted, stop = math.nan, {}, False, False

    sigint = StopRequest.install()
    model.train()
    try:
        while position["epoch"] < tc.epochs and not stop:
            epoch = position["epoch"]
            order = epoch_order(n, epoch, tc.seed, tc.batch_size)
            bar = progress_bar(total=steps_per_epoch, initial=position["step_in_epoch"],
                               desc=f"epoch {epoch + 1}/{tc.epochs}", unit="step",
                               disable=not (progress and main))
            while position["step_in_epoch"] < steps_per_epoch:
                if max_steps is not None and position["global_step"] >= max_steps:
                    stop = True
                    break
                if sigint.hit:
                    stop = interrupted = True
                    break
                t0 = time.perf_counter()
                idx = torch.as_tensor(order[position["step_in_epoch"]][rank::world], device=dev)
                batch = {k: v[idx] for k, v in tensors.items()}
                loss, parts = net(batch, _step_generator(tc.seed, position["global_step"]),
                                  position["global_step"])
                run.step(loss, tc.grad_clip)
                step_time += time.perf_counter() - t0
                seen += idx.numel()
                last_loss = parts["loss"]
                run.log_step(parts, tc.log_every)
                bar.set_postfix(loss=f"{last_loss:.3f}", kl=f"{parts['kl']:.2f}",
                                agents_s=f"{seen / max(step_time, 1e-9):.0f}")
                bar.update(1)
            bar.close()
            if stop:
                break
            run.end_epoch()
            log("train", "agents_per_s", seen / max(step_time, 1e-9))
            if main and val_agents is not None and len(val_agents):
                val_metrics = evaluate_agents(model, val_agents, cfg, dev)
                for k, v in val_metrics.items():
                    log("val", k, v)
            run.checkpoint()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        sigint.restore()
    run.checkpoint()
    return TrainResult(run=out, epochs_done=position["epoch"],
                       global_step=position["global_step"], interrupted=interrupted,
                       last_loss=last_loss, train_agents=n, val=val_metrics,
                       agents_per_s=seen / max(step_time, 1e-9),
                       wall_s=time.perf_counter() - run.t_start)
