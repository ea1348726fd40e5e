"""Training, resume, Ctrl-C, inference and CLI of the learned detector on tiny toy worlds."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import tiny
import torch
import torch.distributed as dist
from toyworld import make_toy_workspace
from typer.testing import CliRunner

import futuredet.train as train_mod
from fd.cli import app, main
from futuredet.config import CONFIG_VERSION, INFERENCE_KEYS, Method, apply_overrides, make_config
from futuredet.frames import load_frames
from futuredet.infer import infer, load_run
from futuredet.train import epoch_order, train
from pipeline.errors import FdInputError
from pipeline.schemas import DETECTIONS, PREDICTIONS, TRAIN_LOG
from pipeline.workspace import Workspace
from reports.plots import plot_bev

# the shared toy is never written: no point cache in it
SMALL = tiny.overrides("num_workers=0", "val_split=train", tiny.NO_CACHE)
TOY = tiny.TOY


# `toy`: the session's shared toy workspace (conftest.py); a test that writes into a
# workspace makes its own


def small(*extra: str, method: Method = Method.DETECTOR):
    return apply_overrides(make_config(method), [*SMALL, *extra])


def test_epoch_order_is_a_padded_sharded_permutation():
    a = epoch_order(5, 3, 0, 0, 2, 2)
    b = epoch_order(5, 3, 0, 1, 2, 2)
    assert len(a) == len(b) == 4 and set(a + b) == set(range(5))
    assert a == epoch_order(5, 3, 0, 0, 2, 2) and a != epoch_order(5, 4, 0, 0, 2, 2)


@pytest.mark.slow
def test_overfit_reaches_ap_det(toy, tmp_path):
    """A handful of frames, no augmentation: car AP_det (evaluator, paper profile) ≥ 0.9."""
    # 60 epochs (was 40 before the lag-bin channels and dense velocity targets: with them 40
    # gave 0.897 at seed 0, 0.991 at seed 1; 60 gives 0.942 at seed 0)
    cfg = small("classes=car", "nsweeps=2", "epochs=60", "lr_max=5e-3", "augment=false",
                "pct_start=0.3", "validate=false")
    r = train(cfg, toy, tmp_path / "run", progress=False)
    assert r.global_step == 120 and not r.interrupted
    cfg, model = load_run(tmp_path / "run")
    frames = load_frames(Workspace(toy), cfg, "train")
    val = train_mod.validate(model, cfg, toy, frames)
    assert val["AP_det/car"] >= 0.9
    log = pq.read_table(tmp_path / "run" / "train_log.parquet")
    assert log.schema.equals(TRAIN_LOG)
    loss = [row["value"] for row in log.to_pylist() if row["metric"] == "loss"]
    assert loss[-1] < 0.5 * loss[0]


def _state(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.pt", weights_only=True)


@pytest.mark.slow
@pytest.mark.parametrize("stop_at", [3, 4])  # 4: after an epoch's last step, before its end
def test_resume_is_exact(toy, tmp_path, stop_at):
    """Stopped mid-epoch, or at (epoch 0, step 4) — the last step done, the epoch not yet
    ended (where a Ctrl-C after the last step saves): the resumed run equals the full one."""
    cfg = small("epochs=2", "batch_size=1", "validate=false", "log_every=1")
    full = train(cfg, toy, tmp_path / "full", progress=False)
    assert full.global_step == 8
    part = train(cfg, toy, tmp_path / "part", max_steps=stop_at, progress=False)
    assert part.global_step == stop_at and part.epochs_done == 0
    assert _state(tmp_path / "part")["position"] == {"epoch": 0, "step_in_epoch": stop_at,
                                                     "global_step": stop_at}
    with pytest.raises(FdInputError, match="--resume"):
        train(cfg, toy, tmp_path / "part", progress=False)
    with pytest.raises(FdInputError, match="differs"):
        train(small("epochs=3"), toy, tmp_path / "part", resume=True, progress=False)
    rest = train(None, toy, tmp_path / "part", resume=True, progress=False)
    assert rest.global_step == 8 and rest.epochs_done == 2
    a, b = _state(tmp_path / "full"), _state(tmp_path / "part")
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=1e-6)
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 8
    steps = [r["step"] for r in pq.read_table(tmp_path / "part" / "train_log.parquet").to_pylist()
             if r["metric"] == "loss"]
    assert steps == sorted(steps) and len(steps) == 8


@pytest.mark.slow
def test_ctrl_c_leaves_resumable_checkpoint(toy, tmp_path, monkeypatch):
    cfg = small("epochs=1", "batch_size=1", "validate=false")
    real_loss = train_mod.detection_loss
    calls = {"n": 0}

    def loss_then_interrupt(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            signal.raise_signal(signal.SIGINT)  # handled: the step completes, then it stops
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(train_mod, "detection_loss", loss_then_interrupt)
    r = train(cfg, toy, tmp_path / "run", progress=False)
    assert r.interrupted and r.global_step == 2
    assert _state(tmp_path / "run")["position"] == {"epoch": 0, "step_in_epoch": 2,
                                                    "global_step": 2}
    monkeypatch.setattr(train_mod, "detection_loss", real_loss)
    r = train(None, toy, tmp_path / "run", resume=True, progress=False)
    assert r.global_step == 4 and r.epochs_done == 1 and not r.interrupted


@pytest.mark.slow
def test_infer_writes_global_detections(toy, tmp_path):
    cfg = small("epochs=1", "validate=false", "max_objects=8", "score_threshold=0.0")
    train(cfg, toy, tmp_path / "run", progress=False)
    r = infer(tmp_path / "run", toy, tmp_path / "det.parquet", split="train", progress=False,
              num_workers=0)
    t = pq.read_table(r.out)
    assert t.schema.equals(DETECTIONS) and t.num_rows == r.rows > 0
    assert set(t.column("class").to_pylist()) <= {"car", "pedestrian"}
    assert len(set(t.column("detection_id").to_pylist())) == t.num_rows
    # boxes are global: the toy ego sits at (5, −3) with the grid ±12.8 m around it; an
    # untrained centre offset may push a corner peak a little past the grid (measured: 3 mm)
    x, y = t.column("x_m").to_numpy(), t.column("y_m").to_numpy()
    assert np.all(np.hypot(x - 5, y + 3) < 12.8 * np.sqrt(2) + 0.5)
    with pytest.raises(FdInputError, match="split"):
        infer(tmp_path / "run", toy, tmp_path / "d2.parquet", split="nope", progress=False)
    with pytest.raises(FdInputError, match="not a training run"):
        infer(tmp_path, toy, tmp_path / "d3.parquet", progress=False)


def test_cli_train_infer_and_errors(toy, tmp_path):
    runner = CliRunner()
    args = ["train", "--data", str(toy), "--out", str(tmp_path / "run"), "--max-steps", "1"]
    for s in SMALL + ["validate=false"]:
        args += ["--set", s]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "optimizer steps" in res.output and (tmp_path / "run" / "config.json").exists()
    res = runner.invoke(app, ["infer", "--run", str(tmp_path / "run"), "--data", str(toy),
                              "--split", "train", "--out", str(tmp_path / "d.parquet")])
    assert res.exit_code == 0, res.output
    assert "frames/s" in res.output and (tmp_path / "d.parquet").exists()
    with pytest.raises(SystemExit) as exc:
        main(["train", "--data", str(toy), "--out", str(tmp_path / "r2"), "--set", "nope=1"])
    assert exc.value.code == 2


def test_missing_sweeps_message(tmp_path):
    ws = Workspace(make_toy_workspace(tmp_path / "toy", **TOY))  # its own: a file is deleted
    cfg = small("nsweeps=5")  # the toy world has 2 per keyframe: fine (fewer rows, no files)
    frames = load_frames(ws, cfg, "train")
    assert [len(f.paths) for f in frames] == [2] * 4
    frames[0].paths[1].unlink()
    with pytest.raises(FdInputError, match="allow_missing_sweeps"):
        load_frames(ws, cfg, "train")
    ok = load_frames(ws, small("allow_missing_sweeps=true"), "train")
    assert [len(f.paths) for f in ok] == [1, 2, 2, 2]


@pytest.mark.slow
def test_infer_on_real_scene(real_workspace, toy, tmp_path):
    """Real LiDAR path: a toy-trained model on the real scene (one sweep) writes detections."""
    cfg = small("epochs=1", "validate=false", "nsweeps=1", "score_threshold=0.0",
                "max_per_class=5")
    train(cfg, toy, tmp_path / "run", max_steps=1, progress=False)
    r = infer(tmp_path / "run", real_workspace, tmp_path / "real.parquet", split=None,
              progress=False, num_workers=0)
    t = pq.read_table(r.out)
    assert r.frames == 41 and t.num_rows == 41 * 2 * 5
    # global coordinates: near the ego poses of the scene, far from the LiDAR origin
    s = Workspace(real_workspace).read("samples")
    ego = np.stack([s.column("ego_x_m").to_numpy(), s.column("ego_y_m").to_numpy()], 1)
    xy = np.stack([t.column("x_m").to_numpy(), t.column("y_m").to_numpy()], 1)
    assert np.min(np.linalg.norm(xy[:, None] - ego[None], axis=-1), axis=1).max() < 25
    assert np.abs(xy).min() > 100


def _ddp_worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    cfg = small("epochs=1", "batch_size=1", "validate=false")
    r = train(cfg, Path(data), Path(out), max_steps=2, progress=False)
    assert r.global_step == 2
    dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_cpu_processes(toy, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, str(toy), str(tmp_path / "run")),
                                nprocs=2, join=True)
    st = _state(tmp_path / "run")
    assert st["position"]["global_step"] == 2
    # 4 frames / (batch 1 × 2 ranks) = 2 steps per epoch
    assert st["scheduler"]["total_steps"] == 2


@pytest.mark.slow
@pytest.mark.parametrize("method", [Method.FUTUREDET, Method.FAF])
def test_forecasting_runs_write_predictions(toy, tmp_path, method):
    cfg = small("epochs=1", "validate=true", "score_threshold=0.05", "max_per_class=10",
                method=method)
    r = train(cfg, toy, tmp_path / "run", max_steps=2, progress=False)
    assert r.global_step == 2
    ws = tmp_path / "ws"  # a copy: the default output goes into the workspace
    shutil.copytree(toy, ws)
    r = infer(tmp_path / "run", ws, None, split="train", progress=False, num_workers=0)
    assert r.kind == "predictions" and r.out == ws / "predictions" / "run.parquet"
    t = pq.read_table(r.out)
    assert t.schema.equals(PREDICTIONS) and t.num_rows > 0
    step = t.column("step").to_numpy()
    assert np.bincount(step).tolist() == [t.num_rows // 7] * 7  # every hypothesis has 7 steps
    # the BEV plot of a learned method (its detections score below the plot's 0.3 after two
    # steps: an empty selection crashed with ArrowTypeError string vs null)
    png = plot_bev(ws, "s0f1", out=tmp_path / "bev.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    key = np.stack([t.column("detection_id").to_numpy(), t.column("hypothesis").to_numpy()], 1)
    if method is Method.FAF:
        assert (key[:, 1] == 0).all()
    # the step-0 box of every hypothesis of a detection is that detection's box
    s0 = step == 0
    x0 = t.column("x_m").to_numpy()[s0]
    det0 = key[s0, 0]
    for d in np.unique(det0)[:5]:
        assert np.ptp(x0[det0 == d]) == 0
    if method is Method.FUTUREDET:
        # warp-mode rollouts: 5 per detection by default (2 modes over 6 steps allow 64),
        # ranked after its other hypotheses
        def rows(beam: int):
            res = infer(tmp_path / "run", toy, tmp_path / f"beam{beam}.parquet", split="train",
                        progress=False, num_workers=0, overrides=(f"decode.mode_beam={beam}",))
            return pq.read_table(res.out)
        t0, t2 = rows(0), rows(2)
        n_det = len(np.unique(det0))
        assert t2.num_rows == t0.num_rows + 2 * n_det * 7
        assert t.num_rows == t0.num_rows + 5 * n_det * 7
        top = [x.filter(pc.equal(x["hypothesis"], 0)).column("x_m").to_pylist() for x in (t0, t2)]
        assert top[0] == top[1]


def test_infer_accepts_only_inference_keys(toy, tmp_path):
    """After training, `fd infer --set` may change the decoding and which returns are read;
    a key the trained network depends on is an error naming it and what may be set."""
    train(small("epochs=1", "validate=false"), toy, tmp_path / "run", max_steps=1, progress=False)
    assert INFERENCE_KEYS == ("decode.*", "data.nsweeps", "data.allow_missing_sweeps",
                              "data.remove_close_m", "data.point_cache", "train.precision",
                              "train.memory_format")
    for key in ["head_channels=8", "model.warp_modes=0", "classes=car", "data.step_dt_s=0.25",
                "target.vel_scale_mps=2", "train.lr_max=1", "grid.pillar_m=0.4",
                "augment=false", "data.train_split=val"]:
        name = key.split("=")[0]
        with pytest.raises(FdInputError, match=rf"fd infer --set {name}: the trained network "
                           r"depends on \w+\.\w+; after training only decode\.\*, "
                           r"data\.nsweeps, .* may be set"):
            infer(tmp_path / "run", toy, tmp_path / "d.parquet", split="train", progress=False,
                  overrides=(key,))
    assert not (tmp_path / "d.parquet").exists()
    with pytest.raises(FdInputError, match="unknown or ambiguous config key 'nope'"):
        infer(tmp_path / "run", toy, tmp_path / "d.parquet", overrides=("nope=1",),
              progress=False)
    r = infer(tmp_path / "run", toy, tmp_path / "d.parquet", split="train", progress=False,
              num_workers=0, overrides=("decode.score_threshold=0.0", "max_per_class=3",
                                        "nsweeps=1", "data.allow_missing_sweeps=true",
                                        "remove_close_m=0.5", "train.precision=fp32"))
    assert r.rows == 4 * 2 * 3  # every frame: 3 peaks per class above a zero threshold
    # the run's own record is unchanged
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config_version"] == CONFIG_VERSION and saved["decode"]["max_per_class"] == 100


def test_cli_infer_rejects_a_network_key(toy, tmp_path, capsys):
    train(small("epochs=1", "validate=false"), toy, tmp_path / "run", max_steps=1, progress=False)
    with pytest.raises(SystemExit) as exc:
        main(["infer", "--run", str(tmp_path / "run"), "--data", str(toy), "--out",
              str(tmp_path / "d.parquet"), "--set", "model.head_channels=8"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("fd: error: fd infer --set model.head_channels: the trained network "
                          "depends on model.head_channels; after training only decode.*, ")
    assert err.count("\n") == 1


def test_cli_ctrl_c_exits_130_after_the_checkpoint(toy, tmp_path, monkeypatch, capsys):
    real_loss = train_mod.detection_loss
    calls = {"n": 0}

    def loss_then_interrupt(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:
            signal.raise_signal(signal.SIGINT)
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(train_mod, "detection_loss", loss_then_interrupt)
    args = ["train", "--data", str(toy), "--out", str(tmp_path / "run"), "--epochs", "1"]
    for s in SMALL + ["validate=false", "batch_size=1"]:
        args += ["--set", s]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 130
    assert "fd: interrupted" in capsys.readouterr().err
    assert _state(tmp_path / "run")["position"]["global_step"] == 1


def test_corrupt_checkpoint_and_config_are_one_error(toy, tmp_path, capsys):
    run = tmp_path / "run"
    train(small("epochs=1", "validate=false"), toy, run, progress=False, max_steps=1)
    ckpt, cfg = run / "checkpoints" / "last.pt", run / "config.json"
    good_ckpt, good_cfg = ckpt.read_bytes(), cfg.read_bytes()
    cases = [(ckpt, good_ckpt[: len(good_ckpt) // 2], "cannot read checkpoint"),
             (ckpt, b"not a checkpoint", "cannot read checkpoint"),
             (cfg, b"{\"version\": 1, ", "not valid JSON"),
             (cfg, b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
             (cfg, b"[1, 2]", "not a JSON object")]
    for path, data, message in cases:
        path.write_bytes(data)
        with pytest.raises(FdInputError, match=message):
            load_run(run)
        with pytest.raises(FdInputError, match=message):
            train(None, toy, run, resume=True, progress=False)
        with pytest.raises(SystemExit) as exc:
            main(["infer", "--run", str(run), "--data", str(toy), "--split", "train",
                  "--out", str(tmp_path / "d.parquet")])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and err.startswith("fd: error:") and message in err
        assert "Traceback" not in err and not (tmp_path / "d.parquet").exists()
        ckpt.write_bytes(good_ckpt)
        cfg.write_bytes(good_cfg)


def test_data_loading_error_is_one_line(toy, tmp_path, monkeypatch):
    from futuredet.data import FrameDataset

    def broken(self, i):
        raise ValueError("point file damaged\nsecond line")

    monkeypatch.setattr(FrameDataset, "__getitem__", broken)
    with pytest.raises(FdInputError, match="loading the data failed: ValueError: point file "
                                           "damaged$"):
        train(small("epochs=1", "validate=false"), toy, tmp_path / "run", progress=False)


def test_worker_traceback_reduced_to_one_line():
    from fd.cli import _first_line

    msg = ("Caught ValueError in DataLoader worker process 0.\nOriginal Traceback (most "
           "recent call last):\n  File \"x.py\", line 1, in f\nValueError: bad frame")
    assert _first_line(msg) == "ValueError: bad frame"
    msg = ("Caught FdInputError in DataLoader worker process 0.\nOriginal Traceback (most "
           "recent call last):\n  File \"x.py\", line 1, in f\npipeline.errors.FdInputError: "
           "sweep file missing: a.bin")
    assert _first_line(msg) == "sweep file missing: a.bin"  # was "Caught … 0. pipeline.errors.…"


@pytest.mark.slow
def test_failed_validation_is_null_with_a_reason(toy, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise FdInputError("predictions cover 1 of the 4 samples")

    monkeypatch.setattr(train_mod, "evaluate_workspace", refuse)
    cfg = small("epochs=1", "validate=true", "max_objects=8", "score_threshold=0.0")
    r = train(cfg, toy, tmp_path / "run", progress=False)
    assert r.val and all(v is None for v in r.val.values())
    rows = [row for row in pq.read_table(tmp_path / "run" / "train_log.parquet").to_pylist()
            if row["split"] == "val"]
    assert rows and all(row["value"] is None for row in rows)  # not 0.0: no AP was measured
    assert "note" in TRAIN_LOG.names
    assert all(row["note"] == "validation failed: FdInputError: predictions cover 1 of the 4 "
               "samples" for row in rows), rows
