"""`fd infer --run RUN --data W --tracks NAME`: forecast every row of a TRACKS table.

The TRACKS table (`baselines.tracking.TRACKS`: the DETECTIONS columns + track_id,
track_index, age_frames, gap_frames) is read from a path or W/tracks/NAME.parquet. Each
tracked detection becomes an agent (`history.track_agents`: its history is the track's
previous rows; a single-frame track has a history of one state, the detection's velocity),
and gets K = min(k, latent values) hypotheses of all 7 steps in the common PREDICTIONS table:

- hypothesis j decodes the j-th most likely value of z under p(z | x) with the mean controls
  (j = 0: the most likely future), integrated by the class's dynamics;
- step 0 is the detection's own box (velocity as detected, NULL kept); steps 1 … 6: the
  forecast centre, z and size of the detection, heading from the dynamics for cars (the
  detection's heading for pedestrians), velocity from the dynamics;
- detection_score = the detection's score; forecast_score = the score for hypothesis 0 and
  score × p(z_j | x) / p(z_0 | x) × 0.99 for j > 0 (so every lower mode ranks below the mode
  of the same detection).

Rows are sorted by (sample_token, detection_id, hypothesis, step); the table is validated
(`schemas.validate`), carries its covered samples (those the tracks list or have a row in,
within `split`), and is written atomically with `<out stem>.json` (run, tracks, config) beside
it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from pipeline.checkpoints import (
    CHECKPOINT,
    CONFIG_FILE,
    load_checkpoint,
    load_state,
    resolve_device,
)
from pipeline.errors import FdInputError
from pipeline.io import read_json, read_table, write_json_atomic, write_parquet_atomic
from pipeline.methods import Provenance
from pipeline.schemas import (
    DETECTIONS,
    HORIZON_STEPS,
    NUM_STEPS,
    PREDICTIONS,
    check_method_name,
    conform,
    listed_sample_tokens,
    validate,
    with_covered_samples,
)
from pipeline.workspace import OutputKind, Workspace, check_output_path
from trajectron.config import Config, config_from_json, config_to_json
from trajectron.history import Agents, track_agents

SCORE_RULE = "hypothesis 0: detection score; j > 0: score × p(z_j|x) / p(z_0|x) × 0.99"


def _tracks_schema() -> pa.Schema:
    from baselines.tracking import TRACKS  # the TRACKS contract (imported lazily: CLI start-up)

    return TRACKS


def read_run_config(path: Path) -> Config:
    """RUN/config.json of a trajectron run; another model's run, a malformed or missing
    record → FdInputError."""
    record = read_json(path, "run config")
    try:
        return config_from_json(record, str(path))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise FdInputError(f"run config {path} is malformed: {type(exc).__name__}: {exc}") \
            from exc


def load_run(run: Path, device: torch.device):
    """(Config, Trajectron in eval mode) of run folder `run`."""
    from trajectron.model import Trajectron

    run = Path(run)
    cfg = read_run_config(run / CONFIG_FILE)
    state = load_checkpoint(run / CHECKPOINT, device)
    model = Trajectron(cfg).to(device)
    load_state(model.load_state_dict, state, "model", run / CHECKPOINT)
    return cfg, model.eval()


def agent_tensors(agents: Agents, device: torch.device) -> dict[str, torch.Tensor]:
    """The arrays the model reads, as tensors on `device`."""
    return {"hist": torch.as_tensor(agents.hist, device=device),
            "hist_mask": torch.as_tensor(agents.hist_mask, device=device),
            "neigh": torch.as_tensor(agents.neigh, device=device),
            "fut": torch.as_tensor(agents.fut, device=device),
            "fut_mask": torch.as_tensor(agents.fut_mask, device=device),
            "cls": torch.as_tensor(agents.cls, device=device)}


def forecast_agents(model, agents: Agents, k: int, *, batch_size: int = 8192,
                    device: torch.device | None = None) -> dict[str, np.ndarray]:
    """Global forecasts of `agents`: x, y, yaw, vx, vy (N, K, T) float64 (steps 1 … T) and
    prob (N, K) = p(z_j | x), descending in j."""
    device = torch.device("cpu") if device is None else device
    n, steps = len(agents), HORIZON_STEPS
    kk = min(int(k), model.cfg.model.latent_values)
    pos = np.zeros((n, kk, steps, 2))
    head = np.zeros((n, kk, steps))
    vel = np.zeros((n, kk, steps, 2))
    prob = np.zeros((n, kk))
    for lo in range(0, n, batch_size):
        sl = slice(lo, min(n, lo + batch_size))
        t = agent_tensors(agents.take(np.arange(sl.start, sl.stop)), device)
        out = model.forecast(t["hist"], t["hist_mask"], t["neigh"], t["cls"], kk, steps)
        pos[sl] = out["pos"].double().cpu().numpy()
        head[sl] = out["heading"].double().cpu().numpy()
        vel[sl] = out["vel"].double().cpu().numpy()
        prob[sl] = out["prob"].double().cpu().numpy()
    ox, oy, oh = (agents.origin[:, i][:, None, None] for i in range(3))
    c, s = np.cos(oh), np.sin(oh)
    return {"x": ox + c * pos[..., 0] - s * pos[..., 1], "y": oy + s * pos[..., 0] + c * pos[..., 1],
            "yaw": np.pi - np.mod(np.pi - (oh + head), 2 * np.pi),
            "vx": c * vel[..., 0] - s * vel[..., 1], "vy": s * vel[..., 0] + c * vel[..., 1],
            "prob": prob}


def predictions_table(tracks: pa.Table, fc: dict[str, np.ndarray], method: str) -> pa.Table:
    """TRACKS rows (N) + `forecast_agents` output → PREDICTIONS rows (N × K × 7), in the
    tracks' row order, hypothesis, step."""
    n, kk = fc["prob"].shape
    reps = kk * NUM_STEPS
    rows = np.repeat(np.arange(n), reps)
    hyp = np.tile(np.repeat(np.arange(kk), NUM_STEPS), n).astype(np.int16)
    step = np.tile(np.arange(NUM_STEPS), n * kk).astype(np.int8)
    det = tracks.select(DETECTIONS.names)

    def num(name):
        return det.column(name).to_numpy(zero_copy_only=False).astype(np.float64)

    def steps(name, det_value):  # (N, K, 7): step 0 = the detection, then the forecast
        first = np.broadcast_to(det_value[:, None, None], (n, kk, 1))
        return np.concatenate([first, fc[name]], 2).reshape(-1)

    vx0, vy0 = num("vx_mps"), num("vy_mps")
    vx, vy = steps("vx", vx0), steps("vy", vy0)
    null0 = np.repeat(~np.isfinite(vx0) | ~np.isfinite(vy0), reps) & (step == 0)
    score = num("score")
    ratio = fc["prob"] / np.maximum(fc["prob"][:, :1], 1e-30)
    fscore = np.where(np.arange(kk)[None] == 0, score[:, None], score[:, None] * ratio * 0.99)
    take = pa.array(rows, pa.int64())
    cols = {
        "method": pa.array(np.full(rows.size, method, object), pa.string()),
        "sample_token": det.column("sample_token").take(take),
        "detection_id": det.column("detection_id").take(take),
        "hypothesis": pa.array(hyp), "step": pa.array(step),
        "class": det.column("class").take(take),
        "x_m": pa.array(steps("x", num("x_m"))), "y_m": pa.array(steps("y", num("y_m"))),
        "z_m": pa.array(num("z_m")[rows]), "w_m": pa.array(num("w_m")[rows]),
        "l_m": pa.array(num("l_m")[rows]), "h_m": pa.array(num("h_m")[rows]),
        "yaw_rad": pa.array(steps("yaw", num("yaw_rad"))),
        "vx_mps": pa.array(np.where(null0, 0.0, vx), mask=null0),
        "vy_mps": pa.array(np.where(null0, 0.0, vy), mask=null0),
        "detection_score": pa.array(score[rows]),
        "forecast_score": pa.array(np.repeat(fscore.reshape(-1), NUM_STEPS)),
    }
    return pa.table({k: cols[k] for k in PREDICTIONS.names}).cast(PREDICTIONS)


def resolve_tracks(workspace: Path, tracks: str | Path) -> Path:
    """`NAME_OR_PATH` → an existing path: as given, else W/tracks/NAME.parquet."""
    p = Path(tracks)
    if p.exists():
        return p
    cand = Path(workspace) / "tracks" / f"{tracks}.parquet"
    if cand.exists():
        return cand
    raise FdInputError(f"tracks {str(tracks)!r} not found (neither a path nor {cand}); "
                       "write them with `fd track`")


@dataclass(frozen=True)
class InferResult:
    path: Path
    method: str
    agents: int
    rows: int
    hypotheses: int
    seconds: float
    agents_per_s: float
    config: dict = field(default_factory=dict)  # the run's config (`config_to_json`)
    tracks: Path | None = None  # the tracks file forecast


def infer(run: Path, data: Path, tracks: str | Path, out: Path | None = None, *,
          split: str | None = "val", method: str | None = None, k: int = 5,
          batch_size: int = 8192, device: str | None = None,
          provenance: Provenance | None = None) -> InferResult:
    """Forecast the TRACKS table `tracks` (path or W/tracks/NAME.parquet) of workspace `data`
    with run `run` (module doc) into `out` (default W/predictions/<method>.parquet).

    split: keep the tracked detections of that split's samples (None: all). method: the
    predictions' method name (default `<tracks method>+trajectron`). Raises FdInputError for a
    run of another model, unknown or malformed tracks, a bad method name or k < 1, before
    anything is written. Records the methods row as `provenance` says (`pipeline.methods`)."""
    t0 = time.perf_counter()
    if not isinstance(k, int) or k < 1:
        raise FdInputError(f"k must be an integer ≥ 1, got {k!r}")
    if batch_size < 1:
        raise FdInputError(f"batch_size must be ≥ 1, got {batch_size}")
    dev = resolve_device(device)
    ws = Workspace(Path(data))
    ws.prepare_config()
    record = (provenance or Provenance()).recorder(ws.root)
    cfg, model = load_run(Path(run), dev)
    path = resolve_tracks(ws.root, tracks)
    raw = read_table(path, "tracks")
    tr = conform(raw, _tracks_schema(), f"tracks {path}")
    validate(tr.select(DETECTIONS.names), DETECTIONS, f"tracks {path}")
    samples = ws.read("samples", columns=["sample_token", "split", "timestamp_us"])
    covered = set(listed_sample_tokens(raw)) | set(tr.column("sample_token").unique().to_pylist())
    if split is not None:
        in_split = pc.filter(samples.column("sample_token"), pc.equal(samples.column("split"),
                                                                       split)).combine_chunks()
        if len(in_split) == 0:
            raise FdInputError(f"split {split!r} not in the workspace")
        tr = tr.filter(pc.is_in(tr.column("sample_token"), value_set=in_split))
        covered &= set(in_split.to_pylist())
    methods = tr.column("method").unique().to_pylist()
    if len(methods) > 1:
        raise FdInputError(f"tracks {path} hold {len(methods)} methods; one at a time")
    base = methods[0] if methods else path.stem
    name = check_method_name(method if method is not None else f"{base}+trajectron")
    out = Path(out) if out is not None else ws.root / "predictions" / f"{name}.parquet"
    check_output_path(out, OutputKind.FILE)
    tr = tr.sort_by([("sample_token", "ascending"), ("detection_id", "ascending")])
    agents = track_agents(samples, tr, radii=cfg.data.radii(), history=cfg.data.history_steps)
    t1 = time.perf_counter()
    fc = forecast_agents(model, agents, k, batch_size=batch_size, device=dev)
    t_model = time.perf_counter() - t1
    preds = predictions_table(tr, fc, name)
    preds = with_covered_samples(validate(preds, PREDICTIONS, "predictions"), covered)
    write_parquet_atomic(preds, out)
    write_json_atomic({"command": "infer", "method": name, "run": str(run), "tracks": str(path),
                       "split": split, "k": fc["prob"].shape[1], "config": config_to_json(cfg),
                       "forecast_score": SCORE_RULE, "model_seconds": t_model},
                      out.with_suffix(".json"))
    record([name], producer="infer --tracks", kind="predictions", output=out,
           config={**config_to_json(cfg), "infer": {"k": fc["prob"].shape[1]}}, source=path,
           source_method=base if methods else None, run=Path(run))
    secs = time.perf_counter() - t0
    return InferResult(path=out, method=name, agents=len(agents), rows=preds.num_rows,
                       hypotheses=fc["prob"].shape[1], seconds=secs,
                       agents_per_s=len(agents) / max(secs, 1e-9), config=config_to_json(cfg),
                       tracks=path)
