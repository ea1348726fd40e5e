"""Batched inference: a trained run + a workspace → a `detections` table (detector runs) or a
`predictions` table (FutureDet: backcast association; FaF*: integrated velocities), global
frame."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from futuredet.association import Trajectories, associate, integrate_faf
from futuredet.config import (
    Config,
    CvHypothesis,
    MemoryFormat,
    Method,
    Precision,
    apply_inference_overrides,
    config_from_json,
    config_to_json,
)
from futuredet.data import FrameDataset, collate
from futuredet.frames import BOX_COLUMNS, Frame, load_frames, transform_boxes
from futuredet.model import Detector, build_model
from futuredet.pointcache import PointCache
from futuredet.rollout import mode_beam
from futuredet.targets import decode_displacements, decode_step
from pipeline.checkpoints import (
    CHECKPOINT,
    CONFIG_FILE,
    first_line,
    load_checkpoint,
    load_state,
    resolve_device,
)
from pipeline.errors import FdInputError
from pipeline.io import check_writable_dir, read_json, write_json_atomic, write_parquet_atomic
from pipeline.methods import Provenance
from pipeline.progress import progress_bar
from pipeline.schemas import (
    DETECTIONS,
    HORIZON_STEPS,
    PREDICTIONS,
    check_method_name,
    conform,
    validate,
    with_covered_samples,
)
from pipeline.workspace import Workspace


def autocast_dtype(cfg: Config, device: torch.device) -> torch.dtype | None:
    """bf16 for autocast where it pays off (CUDA, or a CPU with bf16/AMX units), else None."""
    p = cfg.train.precision
    if p is Precision.FP32:
        return None
    if p is Precision.BF16:
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if cpu_has_bf16() else None


def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def memory_format(cfg: Config, device: torch.device) -> torch.memory_format:
    """The BEV feature-map layout of `cfg.train.memory_format` on `device` (auto:
    channels_last on CUDA or with bf16 autocast, else contiguous NCHW)."""
    f = cfg.train.memory_format
    if f is MemoryFormat.AUTO:
        fast_nhwc = device.type == "cuda" or autocast_dtype(cfg, device) is not None
        f = MemoryFormat.CHANNELS_LAST if fast_nhwc else MemoryFormat.CONTIGUOUS
    return torch.channels_last if f is MemoryFormat.CHANNELS_LAST else torch.contiguous_format


def workspace_point_cache(cfg: Config, workspace: Path) -> PointCache | None:
    """The point cache of `workspace` when `cfg.data.point_cache` is on, else None."""
    return PointCache.of_workspace(workspace) if cfg.data.point_cache else None


def prepare_model(model: Detector, device: torch.device) -> Detector:
    """`model` on `device` in the layout of `memory_format(model.cfg, device)` (a voxel
    encoder's Conv3d weights in its 3-D form of channels_last)."""
    fmt = memory_format(model.cfg, device)
    model.set_memory_format(fmt)
    model = model.to(device)
    if fmt == torch.channels_last:
        for mod in model.modules():
            if isinstance(mod, torch.nn.Conv3d):
                mod.to(memory_format=torch.channels_last_3d)
            elif isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                mod.to(memory_format=torch.channels_last)
    return model


def load_run(run: Path, device: torch.device | None = None) -> tuple[Config, Detector]:
    """Config and model weights of a run folder (weights_only checkpoint loading)."""
    run = Path(run)
    cfg_path, ckpt = run / CONFIG_FILE, run / CHECKPOINT
    if not cfg_path.exists() or not ckpt.exists():
        if (run / "prepare.json").exists():  # the workspace given where the run belongs
            raise FdInputError(f"{run} is a workspace (it holds prepare.json), not a training "
                               "run folder: --run takes the folder `fd train --data "
                               f"{run} --out runs/NAME` writes, and --data the workspace")
        raise FdInputError(f"{run} is not a training run folder (needs {CONFIG_FILE} and "
                           f"{CHECKPOINT}); train one: `fd train --data W --out {run}`")
    cfg = read_run_config(cfg_path)
    device = device or resolve_device(None)
    state = load_checkpoint(ckpt, device)
    model = build_model(cfg)
    load_state(model.load_state_dict, state, "model", ckpt)
    return cfg, prepare_model(model, device).eval()


def read_run_config(path: Path) -> Config:
    """A run's config.json; unreadable, malformed or too deeply nested → FdInputError."""
    record = read_json(path, "run config")
    if not isinstance(record, dict):
        raise FdInputError(f"run config {path} is not a JSON object")
    try:
        return config_from_json(record, str(path))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FdInputError(f"run config {path} is malformed: {first_line(exc)}") from exc


def next_batch(it):
    """next(it) of a DataLoader iterator; an error in the loading (in a worker process or
    not) → FdInputError with its first line (torch appends the worker's traceback to the
    message). StopIteration and KeyboardInterrupt pass."""
    try:
        return next(it)
    except (StopIteration, KeyboardInterrupt, FdInputError):
        raise
    except Exception as exc:
        raise FdInputError(f"loading the data failed: {first_line(exc)}") from exc


@torch.no_grad()
def predict(model: Detector, frames: list[Frame], cfg: Config, *, batch_size: int = 2,
            device: torch.device | None = None, num_workers: int = 0,
            progress: bool = False,
            point_cache: PointCache | None = None) -> tuple[list[list[dict]], dict]:
    """Decoded peaks for every frame and step: out[frame][step] = dict(boxes (N, 9) in the
    keyframe LiDAR frame, scores, labels, code) as numpy. Also returns timings (s)."""
    device = device or next(model.parameters()).device
    model.eval()
    ds = FrameDataset(frames, cfg, train=False, point_cache=point_cache)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False,
                                         num_workers=num_workers, collate_fn=collate)
    dtype = autocast_dtype(cfg, device)
    out: list[list[dict]] = [None] * len(frames)  # type: ignore[list-item]
    t_data = t_model = t_decode = 0.0
    t0 = time.perf_counter()
    it = iter(loader)
    bar = progress_bar(total=len(frames), desc="infer", unit="frame", disable=not progress)
    while True:
        ta = time.perf_counter()
        try:
            batch = next_batch(it)
        except StopIteration:
            break
        tb = time.perf_counter()
        pts = batch["points"].to(device)
        with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            hm, code, flow = model(pts, batch["batch_size"],
                                   batch["map"].to(device) if "map" in batch else None)
        if device.type == "cuda":
            torch.cuda.synchronize()
        tc = time.perf_counter()
        per_step = [decode_step(hm[:, s], code[:, s], cfg, s) for s in range(hm.shape[1])]
        for bi, idx in enumerate(batch["index"].tolist()):
            out[idx] = [{k: v.cpu().numpy() for k, v in per_step[s][bi].items()}
                        for s in range(len(per_step))]
            if cfg.decode.mode_beam > 0 and flow is not None:
                out[idx][0].update(rollouts(flow[bi].float().cpu().numpy(), out[idx][0], cfg))
        td = time.perf_counter()
        t_data += tb - ta
        t_model += tc - tb
        t_decode += td - tc
        bar.update(batch["batch_size"])
    bar.close()
    total = time.perf_counter() - t0
    return out, {"data_s": t_data, "model_s": t_model, "decode_s": t_decode, "total_s": total}


def rollouts(flow: np.ndarray, step0: dict, cfg: Config) -> dict:
    """One frame's warp flow (S−1, M, 3, H, W) and decoded step-0 peaks → rollout_xy
    (N, B, S, 2) and rollout_logp (N, B): its `decode.mode_beam` most probable mode paths."""
    unit = cfg.target.vel_scale_mps * cfg.data.step_dt_s
    xy, logp = mode_beam(flow, step0["cell"], step0["boxes"][:, :2], cfg.decode.mode_beam,
                         unit_m=unit, code_to_cells=unit / cfg.out_cell_m,
                         max_code=cfg.model.warp_max_code)
    return {"rollout_xy": xy, "rollout_logp": logp}


def detections_table(frames: list[Frame], results: list[list[dict]], cfg: Config,
                     method: str) -> pa.Table:
    """Step-0 peaks of every frame → `detections` rows in global coordinates."""
    names = np.array([c.value for c in cfg.data.classes], dtype=object)
    boxes, scores, labels, tokens = [], [], [], []
    for frame, res in zip(frames, results):
        r = res[0]
        if len(r["scores"]) == 0:
            continue
        boxes.append(transform_boxes(r["boxes"].astype(np.float64), frame.lidar_to_global))
        scores.append(r["scores"].astype(np.float64))
        labels.append(r["labels"])
        tokens.append(np.full(len(r["scores"]), frame.sample_token, dtype=object))
    if not boxes:
        return DETECTIONS.empty_table()
    b = np.concatenate(boxes)
    n = len(b)
    cols = {"method": pa.array([method] * n), "sample_token": pa.array(np.concatenate(tokens)),
            "detection_id": pa.array(np.arange(n, dtype=np.int64)),
            "class": pa.array(names[np.concatenate(labels)])}
    for j, c in enumerate(BOX_COLUMNS):
        cols[c] = pa.array(b[:, j])
    cols["score"] = pa.array(np.concatenate(scores))
    return conform(pa.table(cols), DETECTIONS, "detections")


def class_gates(cfg: Config) -> np.ndarray:
    """(C,) backcast association gate (m) per class index."""
    return np.array(cfg.decode.gate_m.values(cfg.data.classes))


def associate_steps(res: list[dict], cfg: Config) -> Trajectories:
    """One frame's decoded FutureDet steps → its trajectories, with the run's `decode.*`
    association settings."""
    d = cfg.decode
    return associate([r["boxes"].astype(np.float64) for r in res],
                     [r["scores"].astype(np.float64) for r in res],
                     [r["labels"] for r in res], dt_s=cfg.data.step_dt_s, gates_m=class_gates(cfg),
                     rank=d.rank, max_hypotheses=d.max_hypotheses,
                     cv_always=d.cv_hypothesis is CvHypothesis.ALWAYS,
                     cv_first_below=d.cv_first_below, rollouts=_rollouts_of(res[0], d.mode_beam))


def _rollouts_of(step0: dict, beam: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The first `beam` rollouts predict() attached to the step-0 peaks, or None."""
    if beam <= 0 or "rollout_xy" not in step0:
        return None
    return step0["rollout_xy"][:, :beam], step0["rollout_logp"][:, :beam]


def frame_trajectories(res: list[dict], cfg: Config):
    """One frame's decoded steps → (detection (T,), hypothesis (T,), boxes (T, 7, 9) in the
    keyframe LiDAR frame, detection_score (T,), forecast_score (T,), label (T,))."""
    dt = cfg.data.step_dt_s
    r0 = res[0]
    n = len(r0["scores"])
    if cfg.method is Method.FUTUREDET:
        tr = associate_steps(res, cfg)
        return (tr.detection, tr.hypothesis, tr.boxes, tr.detection_score, tr.forecast_score,
                r0["labels"][tr.detection])
    b0 = r0["boxes"].astype(np.float64)
    if cfg.method is Method.FAF:
        disp = decode_displacements(r0["code"].astype(np.float64), cfg)
    else:  # detector: constant velocity
        disp = np.repeat(np.nan_to_num(b0[:, None, 7:9]) * dt, HORIZON_STEPS, axis=1)
    boxes = integrate_faf(b0, disp, dt)
    score = r0["scores"].astype(np.float64)
    return (np.arange(n), np.zeros(n, np.int64), boxes, score, score, r0["labels"])


def predictions_table(frames: list[Frame], results: list[list[dict]], cfg: Config,
                      method: str) -> pa.Table:
    """All steps and hypotheses of every frame → `predictions` rows in global coordinates."""
    names = np.array([c.value for c in cfg.data.classes], dtype=object)
    parts = {k: [] for k in ("tok", "det", "hyp", "step", "cls", "box", "ds", "fs")}
    offset = 0
    for frame, res in zip(frames, results):
        det, hyp, boxes, ds, fs, lab = frame_trajectories(res, cfg)
        t, s_n = boxes.shape[:2]
        if t == 0:
            continue
        g = transform_boxes(boxes.reshape(-1, 9), frame.lidar_to_global)
        parts["box"].append(g)
        parts["tok"].append(np.full(t * s_n, frame.sample_token, dtype=object))
        parts["det"].append(np.repeat(det + offset, s_n))
        parts["hyp"].append(np.repeat(hyp, s_n))
        parts["step"].append(np.tile(np.arange(s_n), t))
        parts["cls"].append(np.repeat(names[lab], s_n))
        parts["ds"].append(np.repeat(ds, s_n))
        parts["fs"].append(np.repeat(fs, s_n))
        offset += len(res[0]["scores"])
    if not parts["box"]:
        return PREDICTIONS.empty_table()
    c = {k: np.concatenate(v) for k, v in parts.items()}
    n = len(c["box"])
    cols = {"method": pa.array([method] * n), "sample_token": pa.array(c["tok"]),
            "detection_id": pa.array(c["det"].astype(np.int64)),
            "hypothesis": pa.array(c["hyp"].astype(np.int16)),
            "step": pa.array(c["step"].astype(np.int8)), "class": pa.array(c["cls"])}
    for j, name in enumerate(BOX_COLUMNS):
        cols[name] = pa.array(c["box"][:, j])
    cols["detection_score"] = pa.array(c["ds"])
    cols["forecast_score"] = pa.array(c["fs"])
    return conform(pa.table(cols), PREDICTIONS, "predictions")


@dataclass(frozen=True)
class InferResult:
    out: Path
    kind: str  # detections | predictions
    method: str
    frames: int
    rows: int
    frames_per_s: float
    timings: dict
    config: dict = field(default_factory=dict)  # the resolved config (`config_to_json`)


def infer(run: Path, data: Path, out: Path | None = None, *, split: str | None = "val",
          method: str | None = None, batch_size: int = 2, device: str | None = None,
          num_workers: int = 1, progress: bool = True, overrides: tuple[str, ...] = (),
          provenance: Provenance | None = None) -> InferResult:
    """Run a trained model on the samples of `split` (all when None) and write its table
    (detector: detections; FutureDet / FaF*: predictions) to `out` (a .parquet file, or a
    folder → out/<method>.parquet; default data/<table>/<method>.parquet). Raises
    FdInputError on bad input, nothing written. `overrides`: `key=value` settings of
    `futuredet.config.INFERENCE_KEYS` only (the trained network depends on the others).
    The method name (`--method`, else the run folder's name) must pass
    `schemas.check_method_name`; the table is validated (`schemas.validate`) and covers every
    inferred sample (`schemas.COVERED_KEY`), detections there or not. Beside the table:
    <out stem>.json (the run, split and resolved config); its methods row is recorded as
    `provenance` says (`pipeline.methods`)."""
    if method is not None:
        check_method_name(method)
    elif Path(run).is_dir():
        try:
            check_method_name(Path(run).resolve().name)
        except FdInputError as exc:
            raise FdInputError(f"{exc} (the run folder's name; pass --method)") from None
    dev = resolve_device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FdInputError("--device cuda requested but CUDA is not available")
    cfg, model = load_run(Path(run), dev)
    cfg = apply_inference_overrides(cfg, overrides)
    model.cfg = cfg
    method = method or Path(run).resolve().name
    kind = "detections" if cfg.method is Method.DETECTOR else "predictions"
    ws = Workspace(Path(data))
    frames = load_frames(ws, cfg, split)
    out = Path(out) if out else ws.root / kind / f"{method}.parquet"
    if out.suffix != ".parquet":
        out = out / f"{method}.parquet"
    check_writable_dir(out.parent)
    record = (provenance or Provenance()).recorder(ws.root)
    results, timings = predict(model, frames, cfg, batch_size=batch_size, device=dev,
                               num_workers=num_workers, progress=progress,
                               point_cache=workspace_point_cache(cfg, ws.root))
    t0 = time.perf_counter()
    table = (detections_table if kind == "detections" else predictions_table)(
        frames, results, cfg, method)
    timings["assoc_s"] = time.perf_counter() - t0
    timings["total_s"] += timings["assoc_s"]
    schema = DETECTIONS if kind == "detections" else PREDICTIONS
    table = with_covered_samples(validate(table, schema, kind), [f.sample_token for f in frames])
    write_parquet_atomic(table, out)
    record_json = config_to_json(cfg)
    write_json_atomic({"command": "infer", "method": method, "run": str(run), "split": split,
                       "kind": kind, "config": record_json}, out.with_suffix(".json"))
    record([method], producer="infer", kind=kind, output=out, config=record_json, run=Path(run))
    fps = len(frames) / max(timings["total_s"], 1e-9)
    return InferResult(out=out, kind=kind, method=method, frames=len(frames), rows=table.num_rows,
                       frames_per_s=fps, timings=timings, config=record_json)
