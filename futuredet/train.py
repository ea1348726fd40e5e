"""`fd train`: seeded, resumable training with AdamW + one-cycle LR, bf16 autocast, gradient
clipping, per-epoch checkpoints and validation, and torch.distributed (torchrun) support.

Run folder:
    config.json            resolved Config (written before the first step)
    checkpoints/last.pt    model + optimizer + scheduler + position (every epoch, on Ctrl-C,
                           and at --max-steps); loaded with torch.load(weights_only=True)
    train_log.parquet      long-form loss curve and validation metrics (TRAIN_LOG schema)

Exact resume: the sample order of epoch e is a permutation seeded by (seed, e), augmentation
is seeded by (seed, e, sample index), so a resumed run replays the remaining batches of an
uninterrupted one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from futuredet.config import Config, Method, config_to_json
from futuredet.copypaste import build_database, load_database, save_database
from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames
from futuredet.infer import (
    autocast_dtype,
    detections_table,
    next_batch,
    predict,
    predictions_table,
    prepare_model,
    read_run_config,
    workspace_point_cache,
)
from futuredet.losses import detection_loss
from futuredet.model import build_model, compile_dense
from pipeline.checkpoints import (
    RunState,
    StopRequest,
    init_distributed,
    resolve_device,
    resume_state,
    start_run,
    training_config,
)
from pipeline.classes import KS
from pipeline.errors import FdInputError
from pipeline.evaluate import GroundTruth, evaluate_workspace
from pipeline.progress import progress_bar
from pipeline.schemas import HORIZON_STEPS
from pipeline.workspace import Workspace


@dataclass(frozen=True)
class TrainResult:
    run: Path
    epochs_done: int
    global_step: int
    interrupted: bool
    last_loss: float
    val: dict = field(default_factory=dict)  # metric → value of the last validation
    samples_per_s: float = 0.0
    data_share: float = 0.0  # fraction of step time spent waiting for data


def epoch_order(n: int, epoch: int, seed: int, rank: int, world: int, batch_size: int) -> list[int]:
    """This rank's sample indices for one epoch: a (seed, epoch) permutation padded by
    wrapping to a multiple of batch_size × world, then split round-robin by rank."""
    perm = np.random.default_rng([seed, epoch, 7]).permutation(n)
    per = batch_size * world
    total = math.ceil(n / per) * per
    perm = np.resize(perm, total)
    return perm[rank::world].tolist()


@dataclass(frozen=True)
class Validation:
    """Validation metrics by name; None where the evaluation failed, `reason` saying why
    (a real 0.0, e.g. no detections at all, stays 0.0)."""

    values: dict[str, float | None]
    reason: str | None = None

    def __getitem__(self, name: str) -> float | None:
        return self.values[name]


def validate(model, cfg: Config, data: Path, frames, gt=None) -> Validation:
    """Metrics on `frames` via the evaluator's API (paper profile, thresholds averaged):
    AP_det/<class> (all subclasses, K=1) and mAP_det over classes; for FutureDet / FaF*
    also mAP_f/<class>/K1 and /K5 (mean over motion subclasses)."""
    results, _ = predict(model, frames, cfg, batch_size=cfg.train.batch_size,
                         point_cache=workspace_point_cache(cfg, data))
    forecasting = cfg.method is not Method.DETECTOR
    table = (predictions_table if forecasting else detections_table)(frames, results, cfg, "val")
    classes = [c.value for c in cfg.data.classes]
    out = {f"AP_det/{c}": 0.0 for c in classes}
    if forecasting:
        out.update({f"mAP_f/{c}/K{k}": 0.0 for c in classes for k in KS})
    reason = None
    if table.num_rows:
        try:
            res = evaluate_workspace(data, table, split=None, classes=classes,
                                     ks=KS if forecasting else (1,),
                                     horizon_steps=HORIZON_STEPS if forecasting else 0, gt=gt,
                                     sample_tokens=[f.sample_token for f in frames])
            for c in classes:
                out[f"AP_det/{c}"] = res.value("AP_det", cls=c, k=1)
                if forecasting:
                    for k in KS:
                        out[f"mAP_f/{c}/K{k}"] = res.value("AP_f", cls=c, subclass="mean", k=k)
        except (FdInputError, KeyError) as exc:  # the evaluator refused, or a row is missing
            reason = f"validation failed: {type(exc).__name__}: {' '.join(str(exc).split())}"
            out = dict.fromkeys(out)
    ap = [out[f"AP_det/{c}"] for c in classes]
    out["mAP_det"] = None if None in ap else float(np.mean(ap))
    return Validation(out, reason)


def train(cfg: Config | None, data: Path, out: Path, *, resume: bool = False,
          max_steps: int | None = None, device: str | None = None,
          progress: bool = True) -> TrainResult:
    """Train `cfg` on the workspace `data` into the run folder `out` (see module doc).

    resume: continue from out/checkpoints/last.pt with the run's saved config (cfg may be
    None). max_steps: stop (with a checkpoint) after this many optimizer steps in total."""
    out = Path(out)
    dev = resolve_device(device)
    cfg = training_config(cfg, out, resume, read_run_config)
    ws = Workspace(Path(data))
    train_frames = load_frames(ws, cfg, cfg.data.train_split)
    val_frames = []
    if cfg.train.validate:
        splits = set(ws.read("samples", columns=["split"]).column("split").to_pylist())
        if cfg.data.val_split in splits:  # a workspace without a val split trains unvalidated
            val_frames = load_frames(ws, cfg, cfg.data.val_split)
        if cfg.train.val_max_samples > 0:
            val_frames = val_frames[:cfg.train.val_max_samples]

    dev, rank, world = init_distributed(dev)
    main = rank == 0
    if main:
        start_run(out, config_to_json(cfg), resume)

    tc = cfg.train
    torch.manual_seed(tc.seed)
    model = prepare_model(build_model(cfg), dev)
    if tc.compile:
        compile_dense(model)
    steps_per_epoch = len(epoch_order(len(train_frames), 0, tc.seed, 0, world, tc.batch_size)) \
        // tc.batch_size
    total_steps = max(1, tc.epochs * steps_per_epoch)
    optimizer = torch.optim.AdamW(model.parameters(), lr=tc.lr_max / tc.div_factor,
                                  weight_decay=tc.weight_decay)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=tc.lr_max, total_steps=total_steps, pct_start=tc.pct_start,
        div_factor=tc.div_factor, base_momentum=0.85, max_momentum=0.95)
    position, log_rows = resume_state(out, dev, model, optimizer, scheduler) if resume \
        else (None, None)
    net = model
    if world > 1:
        if dev.type == "cuda":  # batch statistics over all GPUs (same state-dict keys)
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dev.index] if dev.type == "cuda" else None)
    dtype = autocast_dtype(cfg, dev)
    cache = workspace_point_cache(cfg, Path(data))
    database = None
    if cfg.data.augment and cfg.data.copy_paste:
        if main and load_database(out) is None:
            save_database(build_database(train_frames, cfg, progress=progress,
                                         point_cache=cache), out)
        if world > 1:
            dist.barrier()
        database = load_database(out)
    dataset = FrameDataset(train_frames, cfg, train=True, seed=tc.seed, database=database,
                           point_cache=cache)
    gt = None
    if main and val_frames:
        gt = GroundTruth.from_workspace(Path(data))

    run = RunState(out, model, optimizer, scheduler, config_to_json(cfg), position=position,
                   rows=log_rows, main=main, world=world)
    position, log = run.position, run.log
    last_loss, val_metrics = math.nan, {}
    interrupted = False
    data_time = step_time = 0.0
    samples_seen = 0

    stop = False
    sigint = StopRequest.install()  # Ctrl-C: finish the step, checkpoint; twice: abort at once
    try:
        while position["epoch"] < tc.epochs and not stop:
            epoch = position["epoch"]
            dataset.epoch = epoch
            order = epoch_order(len(train_frames), epoch, tc.seed, rank, world, tc.batch_size)
            order = order[position["step_in_epoch"] * tc.batch_size:]
            loader = torch.utils.data.DataLoader(
                torch.utils.data.Subset(dataset, order), batch_size=tc.batch_size,
                shuffle=False, num_workers=tc.num_workers, collate_fn=collate,
                persistent_workers=False)
            model.train()
            bar = progress_bar(total=steps_per_epoch, initial=position["step_in_epoch"],
                               desc=f"epoch {epoch + 1}/{tc.epochs}", unit="step",
                               disable=not (progress and main))
            it = iter(loader)
            while True:
                if max_steps is not None and position["global_step"] >= max_steps:
                    stop = True
                    break
                if sigint.hit:
                    stop = interrupted = True
                    break
                t0 = time.perf_counter()
                try:
                    batch = next_batch(it)
                except StopIteration:
                    break
                except FdInputError:
                    if not sigint.hit:  # else a loader worker stopped by the same Ctrl-C
                        raise
                    stop = interrupted = True
                    break
                t1 = time.perf_counter()
                batch = {k: v.to(dev) if torch.is_tensor(v) else v for k, v in batch.items()}
                with torch.autocast(dev.type, dtype=dtype or torch.float32,
                                    enabled=dtype is not None):
                    hm, code, flow = net(batch["points"], batch["batch_size"], batch.get("map"))
                loss, parts = detection_loss(hm, code, batch, cfg, flow)
                run.step(loss, tc.grad_clip)
                t2 = time.perf_counter()
                data_time += t1 - t0
                step_time += t2 - t0
                samples_seen += batch["batch_size"] * world
                last_loss = parts["loss"]
                run.log_step(parts, tc.log_every)
                rate = samples_seen / max(step_time, 1e-9)
                bar.set_postfix(loss=f"{last_loss:.3f}", lr=f"{scheduler.get_last_lr()[0]:.2e}",
                                fps=f"{rate:.1f}")
                bar.update(1)
            bar.close()
            if stop:
                break
            run.end_epoch()
            log("train", "samples_per_s", samples_seen / max(step_time, 1e-9))
            log("train", "data_share", data_time / max(step_time, 1e-9))
            if main and val_frames:
                val = validate(model, cfg, Path(data), val_frames, gt)
                val_metrics = val.values
                for k, v in val_metrics.items():
                    log("val", k, v, val.reason)
            run.checkpoint()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        sigint.restore()
    run.checkpoint()
    return TrainResult(run=out, epochs_done=position["epoch"], global_step=position["global_step"],
                       interrupted=interrupted, last_loss=last_loss, val=val_metrics,
                       samples_per_s=samples_seen / max(step_time, 1e-9),
                       data_share=data_time / max(step_time, 1e-9))
