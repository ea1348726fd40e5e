"""The training fast path: the tensor layout, the point cache and the compiled model.

Each is a way of computing the same thing: the layouts and the compiled model give the same
loss on a fixed batch (to float reassociation), the cache gives bit-identical frames."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import tiny
import torch
from toyworld import make_toy_workspace

import futuredet.model as model_mod
from futuredet.config import Method, apply_overrides, make_config
from futuredet.data import FrameDataset, collate
from futuredet.frames import load_frames, load_points
from futuredet.infer import memory_format, prepare_model
from futuredet.losses import detection_loss
from futuredet.model import build_model, compile_dense
from futuredet.pointcache import CACHE_SUBDIR, PointCache, entry_key
from futuredet.train import train
from pipeline.workspace import Workspace

SMALL = tiny.overrides("recurrent_channels=16", "val_split=train", "train.precision=fp32")


def small(*extra: str, method: Method = Method.FUTUREDET):
    return apply_overrides(make_config(method), [*SMALL, *extra])


@pytest.fixture
def toy(tmp_path) -> Path:
    """A toy workspace of this test's own (the cache writes into it)."""
    return make_toy_workspace(tmp_path / "toy", frames=4, nsweeps=3, cars=3, pedestrians=2,
                              extent_m=8, car_speed_max_mps=4.0)


def _batch(cfg, ws: Path) -> dict:
    frames = load_frames(Workspace(ws), cfg, "train")
    ds = FrameDataset(frames, cfg, train=True, seed=0)
    return collate([ds[0], ds[1]])


def _loss(cfg, batch: dict, *, fmt=None, compiled: bool = False) -> tuple[float, list]:
    torch.manual_seed(0)
    model = build_model(cfg)
    if fmt is not None:
        model.set_memory_format(fmt)
        model = model.to(memory_format=fmt)
    if compiled:
        assert compile_dense(model)
    model.train()
    hm, code, flow = model(batch["points"], batch["batch_size"])
    loss, _ = detection_loss(hm, code, batch, cfg, flow)
    loss.backward()
    grads = [p.grad.detach().clone() for p in model.parameters() if p.grad is not None]
    return float(loss.detach()), grads


@pytest.mark.parametrize("method", [Method.DETECTOR,
                                    pytest.param(Method.FUTUREDET, marks=pytest.mark.slow)])
def test_layouts_give_the_same_loss_and_gradients(toy, method):
    """channels_last and NCHW are the same network. The detector: loss to 1e-5 relative and
    every gradient to 2e-3 of its scale (float sums in another order; measured: below 1e-3 with
    two torch threads, 1.2e-3 with one, as under `pytest -n 2`). FutureDet: loss to
    2e-4 — its warp rounds displacements to whole cells and gates cells by heat, so a sum in
    another order can move a cell's features one cell (measured: 1.3e-4 on this batch)."""
    cfg = small(method=method)
    batch = _batch(cfg, toy)
    a, ga = _loss(cfg, batch, fmt=torch.channels_last)
    b, gb = _loss(cfg, batch, fmt=torch.contiguous_format)
    assert len(ga) == len(gb) > 10
    if method is Method.FUTUREDET:
        assert a == pytest.approx(b, rel=2e-4)
        return
    assert a == pytest.approx(b, rel=1e-5)
    for x, y in zip(ga, gb):
        assert float((x - y).norm()) <= 2e-3 * float(y.norm()) + 1e-8


def test_auto_layout_follows_the_precision():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert memory_format(small("train.precision=fp32"), cpu) == torch.contiguous_format
    assert memory_format(small("train.precision=bf16"), cpu) == torch.channels_last
    assert memory_format(small("train.precision=fp32"), cuda) == torch.channels_last
    assert memory_format(small("train.memory_format=channels_last"), cpu) == torch.channels_last
    assert memory_format(small("train.precision=bf16", "train.memory_format=contiguous"),
                         cpu) == torch.contiguous_format
    model = prepare_model(build_model(small()), cpu)
    conv = model.backbone.blocks[0][0][0].weight
    assert conv.is_contiguous() and model.memory_format == torch.contiguous_format
    model = prepare_model(build_model(small("train.memory_format=channels_last")), cpu)
    conv = model.backbone.blocks[0][0][0].weight
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()


# --- point cache -----------------------------------------------------------------------------

def test_cached_frames_are_bit_identical_and_read_back(toy):
    cfg = small()
    frames = load_frames(Workspace(toy), cfg, "train")
    cache = PointCache.of_workspace(toy)
    first = [cache.load(f, cfg) for f in frames]
    assert (cache.misses, cache.hits) == (len(frames), 0)
    again = [cache.load(f, cfg) for f in frames]
    assert (cache.misses, cache.hits) == (len(frames), len(frames))
    for f, a, b in zip(frames, first, again):
        ref = load_points(f, cfg)
        assert a.dtype == b.dtype == np.float32 and len(ref) > 100
        assert a.tobytes() == b.tobytes() == ref.tobytes()
    assert sorted(p.name for p in (toy / CACHE_SUBDIR).iterdir()) == sorted(
        f"{f.sample_token}.{ext}" for f in frames for ext in ("json", "npy"))
    # the dataset with and without the cache: the same items
    ds_a = FrameDataset(frames, cfg, train=True, seed=3, point_cache=cache)
    ds_b = FrameDataset(frames, cfg, train=True, seed=3)
    for k, v in ds_a[1].items():
        w = ds_b[1][k]
        assert (torch.equal(v, w) if torch.is_tensor(v) else v == w), k


def test_cache_is_rebuilt_when_the_data_config_or_a_source_changes(toy):
    cfg = small()
    frame = load_frames(Workspace(toy), cfg, "train")[0]
    cache = PointCache.of_workspace(toy)
    cache.load(frame, cfg)
    for change in (["data.remove_close_m=3.0"], ["data.nsweeps=1"]):
        other = small(*change)
        f2 = load_frames(Workspace(toy), other, "train")[0]
        assert entry_key(f2, other) != entry_key(frame, cfg)
        before = cache.misses
        got = cache.load(f2, other)
        assert cache.misses == before + 1  # stale: rebuilt, not served
        assert got.tobytes() == load_points(f2, other).tobytes()
        assert len(got) != len(load_points(frame, cfg))
    # a source file rewritten (same size, new contents and time) → a new key
    cache.load(frame, cfg)
    src = frame.paths[0]
    raw = np.fromfile(src, dtype=np.float32).reshape(-1, 5)
    raw[:, 0] += 1.0
    raw.tofile(src)
    st = os.stat(src)
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    hits = cache.hits
    got = cache.load(frame, cfg)
    assert cache.hits == hits and got.tobytes() == load_points(frame, cfg).tobytes()


@pytest.mark.parametrize("damage", ["flip_byte", "truncate", "bad_record", "shape"])
def test_a_corrupt_cache_entry_is_detected_and_rebuilt(toy, damage):
    cfg = small()
    frame = load_frames(Workspace(toy), cfg, "train")[0]
    ref = load_points(frame, cfg)
    PointCache.of_workspace(toy).load(frame, cfg)
    npy = toy / CACHE_SUBDIR / f"{frame.sample_token}.npy"
    rec = npy.with_suffix(".json")
    data = bytearray(npy.read_bytes())
    if damage == "flip_byte":
        data[-7] ^= 0x10  # inside the last point: only the checksum can tell
        npy.write_bytes(bytes(data))
    elif damage == "truncate":
        npy.write_bytes(bytes(data[:len(data) // 2]))
    elif damage == "bad_record":
        rec.write_text("{not json")
    else:
        record = json.loads(rec.read_text())
        record["shape"] = [record["shape"][0] + 1, 5]
        rec.write_text(json.dumps(record))
    cache = PointCache.of_workspace(toy)
    with pytest.warns(UserWarning, match="point cache: corrupt entry rebuilt"):
        got = cache.load(frame, cfg)
    assert got.tobytes() == ref.tobytes() and cache.rebuilt == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert PointCache.of_workspace(toy).load(frame, cfg).tobytes() == ref.tobytes()


def test_an_unwritable_cache_falls_back_to_uncached_loading(toy, tmp_path):
    cfg = small()
    frame = load_frames(Workspace(toy), cfg, "train")[0]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cache = PointCache(blocker / "points")  # under a file: cannot be made
    with pytest.warns(UserWarning, match="cannot be written; loading the sweeps uncached"):
        got = cache.load(frame, cfg)
    assert got.tobytes() == load_points(frame, cfg).tobytes()


@pytest.mark.slow
def test_training_fills_the_cache_and_point_cache_false_leaves_none(toy, tmp_path):
    train(small("epochs=1", "validate=false", "data.point_cache=false"), toy, tmp_path / "a",
          max_steps=1, progress=False)
    assert not (toy / CACHE_SUBDIR).exists()
    train(small("epochs=1", "validate=false"), toy, tmp_path / "b", max_steps=1, progress=False)
    assert len(list((toy / CACHE_SUBDIR).glob("*.npy"))) == 4
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())
    assert cfg["data"]["point_cache"] is True and cfg["train"]["memory_format"] == "auto"


# --- torch.compile ---------------------------------------------------------------------------

@pytest.mark.slow
def test_compiled_and_eager_give_the_same_loss(toy):
    """inductor vs eager on one fixed batch of the detector (one step: a few graphs to
    compile): the loss to 1e-4 relative, each parameter's gradient to 1e-2 of its norm —
    inductor fuses the batch-norm arithmetic and sums in another order."""
    cfg = small(method=Method.DETECTOR)
    batch = _batch(cfg, toy)
    eager, ge = _loss(cfg, batch)
    compiled, gc = _loss(cfg, batch, compiled=True)
    assert compiled == pytest.approx(eager, rel=1e-4)
    for x, y in zip(gc, ge):
        assert float((x - y).norm()) <= 1e-2 * float(y.norm()) + 1e-8


def test_compile_without_a_cxx_compiler_warns_once_and_runs_eager(toy, monkeypatch):
    monkeypatch.setattr(model_mod.shutil, "which", lambda name: None)
    monkeypatch.delenv("CXX", raising=False)
    assert not model_mod.has_cxx_compiler()
    cfg = small(method=Method.DETECTOR)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler found") as record:
        assert compile_dense(model) is False
    assert len(record) == 1
    assert not any("_orig_mod" in k for k in model.state_dict())
    batch = _batch(cfg, toy)
    hm, code, flow = model(batch["points"], batch["batch_size"])
    loss, _ = detection_loss(hm, code, batch, cfg, flow)
    assert float(loss.detach()) == _loss(cfg, batch)[0]  # eager: the very same arithmetic
