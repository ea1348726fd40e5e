"""The Trajectron++-style forecaster (trajectron/): dynamics hand cases, the history builder and
neighbour sums on hand-made tables, training (loss goes down, exact resume) and inference on a
tracks table of the toy world, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
import torch
from toyworld import make_toy_workspace

import trajectron.train as trajectron_train
from baselines.tracking import TRACKS, write_tracks
from pipeline.errors import FdInputError
from pipeline.io import read_table, write_parquet_atomic
from pipeline.schemas import DETECTIONS, GT_BOXES, GT_TRACKS, SAMPLES, mat16
from trajectron.config import config_from_json, config_to_json, make_config
from trajectron.history import Nodes, Radii, build_agents, gt_agents, neighbour_sums
from trajectron.infer import infer
from trajectron.model import Trajectron, integrate, single_integrator, unicycle
from trajectron.train import train

# --- dynamics ---------------------------------------------------------------------------------


def test_unicycle_zero_controls_is_constant_velocity_on_a_line():
    z = torch.zeros(1, 6, dtype=torch.float64)
    pos, head, speed = unicycle(z, z, torch.tensor([2.0], dtype=torch.float64),
                                torch.tensor([0.3], dtype=torch.float64), 0.5)
    t = 0.5 * torch.arange(1, 7, dtype=torch.float64)
    expect = torch.stack([2 * t * math.cos(0.3), 2 * t * math.sin(0.3)], -1)
    torch.testing.assert_close(pos[0], expect, rtol=0, atol=1e-12)
    torch.testing.assert_close(head[0], torch.full((6,), 0.3, dtype=torch.float64))
    torch.testing.assert_close(speed[0], torch.full((6,), 2.0, dtype=torch.float64))


def test_unicycle_constant_yaw_rate_is_a_circle_of_radius_v_over_omega():
    v, w = 2.0, 0.5  # radius 4 m, centre (0, 4)
    a = torch.zeros(1, 6, dtype=torch.float64)
    om = torch.full((1, 6), w, dtype=torch.float64)
    pos, head, _ = unicycle(a, om, torch.tensor([v], dtype=torch.float64),
                            torch.zeros(1, dtype=torch.float64), 0.5)
    t = 0.5 * torch.arange(1, 7, dtype=torch.float64)
    r = v / w
    expect = torch.stack([r * torch.sin(w * t), r * (1 - torch.cos(w * t))], -1)
    torch.testing.assert_close(pos[0], expect, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.hypot(pos[0, :, 0], pos[0, :, 1] - r),
                               torch.full((6,), r, dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(head[0], w * t)
    # constant acceleration on a line: v t + a t² / 2
    pos2, _, speed2 = unicycle(torch.ones(1, 6, dtype=torch.float64), a,
                               torch.tensor([1.0], dtype=torch.float64),
                               torch.zeros(1, dtype=torch.float64), 0.5)
    torch.testing.assert_close(pos2[0, :, 0], t + 0.5 * t ** 2, rtol=0, atol=1e-12)
    torch.testing.assert_close(speed2[0], 1 + t)


def test_single_integrator_and_integrated_gaussian():
    u = torch.tensor([[[1.0, -2.0]] * 6], dtype=torch.float64)
    t = 0.5 * torch.arange(1, 7, dtype=torch.float64)
    torch.testing.assert_close(single_integrator(u, 0.5)[0], torch.stack([t, -2 * t], -1))
    # pedestrian: position variance Δt² Σ σ², diagonal; car with zero controls: a line
    log_std = torch.full((2, 6, 2), math.log(0.2), dtype=torch.float64)
    mean = torch.cat([torch.zeros(1, 6, 2, dtype=torch.float64), u], 0)
    out = integrate(mean, log_std, torch.tensor([0, 1]), torch.tensor([3.0, 0.0],
                    dtype=torch.float64), 0.5, 0.0)
    torch.testing.assert_close(out["pos"][0, :, 0], 3 * t)
    torch.testing.assert_close(out["pos"][1], torch.stack([t, -2 * t], -1))
    k = torch.arange(1, 7, dtype=torch.float64)
    torch.testing.assert_close(out["cov"][1, :, 0, 0], 0.25 * 0.04 * k)
    torch.testing.assert_close(out["cov"][1, :, 0, 1], torch.zeros(6, dtype=torch.float64))
    assert (out["cov"][0, :, 1, 1] > 0).all()  # yaw-rate noise spreads a car sideways
    assert out["cov"][0, 0, 0, 0] == pytest.approx(0.04 * (0.125 ** 2))  # acceleration noise


# --- history and neighbours -------------------------------------------------------------------


def _table(schema: pa.Schema, rows: list[dict]) -> pa.Table:
    """Rows with the schema's other columns filled with neutral values."""
    def default(f):
        if pa.types.is_string(f.type):
            return ""
        if pa.types.is_boolean(f.type):
            return True
        if pa.types.is_fixed_size_list(f.type) or pa.types.is_list(f.type):
            return mat16(np.eye(4))
        return 0
    return pa.Table.from_pylist([{f.name: r.get(f.name, default(f)) if f.name in r or
                                  f.name != "subclass" else None for f in schema} for r in rows],
                                schema=schema)


def _hand_workspace_tables():
    """One scene of frames 0 … 4 (0.5 s apart). Car A drives at 2 m/s along +y (heading
    π/2) but is not annotated at frame 2; car B stands 25 m from A; pedestrian P stands 25 m
    from A on the other side. A has a complete future at frame 4."""
    toks = [f"f{i}" for i in range(5)]
    samples = _table(SAMPLES, [{"sample_token": t, "scene_token": "sc", "scene_name": "sc",
                                "split": "train", "timestamp_us": int(i * 5e5), "frame_idx": i}
                               for i, t in enumerate(toks)])
    tracks, boxes = [], []

    def box(tok, inst, step, x, y, yaw, vx, vy, ts):
        boxes.append({"sample_token": tok, "instance_token": inst, "step": step, "x_m": x,
                      "y_m": y, "yaw_rad": yaw, "vx_mps": vx, "vy_mps": vy, "w_m": 1.0,
                      "l_m": 1.0, "h_m": 1.0, "timestamp_us": ts})
    for i, tok in enumerate(toks):
        for inst, cls in (("A", "car"), ("B", "car"), ("P", "pedestrian")):
            if inst == "A" and i == 2:
                continue
            sub = "linear" if (inst == "A" and i == 4) else None
            tracks.append({"sample_token": tok, "instance_token": inst, "class": cls,
                           "category": "vehicle.car", "subclass": sub})
            if inst == "A":
                # velocity NULL at frame 1 (finite difference stands in), given elsewhere
                v = (None, None) if i == 1 else (0.0, 2.0)
                box(tok, inst, 0, 10.0, 1.0 * i, math.pi / 2, *v, int(i * 5e5))
                if i == 4:
                    for s in range(1, 7):
                        box(tok, inst, s, 10.0, 4.0 + s, math.pi / 2, 0.0, 2.0,
                            int((i + s) * 5e5))
            else:
                box(tok, inst, 0, 10.0 + (25.0 if inst == "B" else -25.0), 1.0 * i, 0.0,
                    0.0, 0.0, int(i * 5e5))
    return samples, _table(GT_TRACKS, tracks), _table(GT_BOXES, boxes)


def test_history_builder_gap_ends_history_and_agent_frame_is_exact():
    samples, tracks, boxes = _hand_workspace_tables()
    ag = gt_agents(samples, tracks, boxes, "train")
    assert len(ag) == 1 and ag.cls.tolist() == [0]
    # frames 4 and 3 only: the missing frame 2 ends the history
    assert ag.hist_mask[0].tolist() == [False] * 6 + [True, True]
    # heading π/2: global +y is the agent's +x; frame 3 is 1 m behind. Velocities past-only:
    # 1 m in 0.5 s at frame 4; 0 at frame 3 (A was not annotated at frame 2: nothing before)
    np.testing.assert_allclose(ag.hist[0, -1], [0, 0, 2, 0, 0], atol=1e-6)
    np.testing.assert_allclose(ag.hist[0, -2], [-1, 0, 0, 0, 0], atol=1e-6)
    central = gt_agents(samples, tracks, boxes, "train", past_velocity=False)
    np.testing.assert_allclose(central.hist[0, -2], [-1, 0, 2, 0, 0], atol=1e-6)  # the devkit's
    assert (ag.hist[0, :6] == 0).all()
    np.testing.assert_allclose(ag.fut[0, :, 0], np.arange(1, 7), atol=1e-6)
    np.testing.assert_allclose(ag.fut[0, :, 1], 0, atol=1e-6)
    assert ag.fut_mask.all()
    np.testing.assert_allclose(ag.origin[0], [10.0, 4.0, math.pi / 2])
    # neighbours: car B at 25 m (within car–car 30 m), pedestrian P at 25 m (beyond 20 m)
    # (B moves along +y beside A at 1 m a frame, so its past velocity equals A's: Δv 0; the
    # devkit-style velocity given for B is 0: Δv −2 along A's x)
    np.testing.assert_allclose(ag.neigh[0, -1, 0], [0, -25, 0, 0, -math.pi / 2, 1], atol=1e-5)
    np.testing.assert_allclose(central.neigh[0, -1, 0], [0, -25, -2, 0, -math.pi / 2, 1],
                               atol=1e-5)
    np.testing.assert_allclose(ag.neigh[0, -1, 1], 0)
    assert (ag.neigh[0, :6] == 0).all()


def test_history_null_velocity_is_a_finite_difference():
    # A's frame 1 velocity is NULL: the finite difference to frame 0 is (0, 2) m/s
    nodes = Nodes(sample=np.array([0, 1]), t_s=np.array([0.0, 0.5]), cls=np.array([0, 0]),
                  x=np.array([0.0, 0.0]), y=np.array([0.0, 1.0]), yaw=np.zeros(2),
                  vx=np.array([np.nan, np.nan]), vy=np.array([np.nan, np.nan]),
                  prev=np.array([-1, 0]))
    ag = build_agents(nodes, np.array([1, 0]))
    np.testing.assert_allclose(ag.hist[0, -1], [0, 0, 0, 2, 0])
    np.testing.assert_allclose(ag.hist[1, -1], [0, 0, 0, 0, 0])  # no previous node: 0
    assert ag.hist_mask[1].sum() == 1


def test_neighbour_sums_per_edge_type_radius():
    # sample 0: a car at the origin, a car and a pedestrian at 25 m, a pedestrian at 9 m;
    # sample 1: a lone car (other samples never count)
    nodes = Nodes(sample=np.array([0, 0, 0, 0, 1]), t_s=np.zeros(5),
                  cls=np.array([0, 0, 1, 1, 0]), x=np.array([0.0, 25.0, 0.0, 9.0, 1.0]),
                  y=np.array([0.0, 0.0, 25.0, 0.0, 0.0]), yaw=np.zeros(5),
                  vx=np.array([0.0, 1.0, 0.0, 0.0, 0.0]), vy=np.zeros(5), prev=np.full(5, -1))
    s = neighbour_sums(nodes, nodes.vx, nodes.vy, Radii())
    count = s[..., 5]  # (node, neighbour class)
    # the car at the origin: the car at 25 m is a car-neighbour (≤ 30 m), the pedestrian at
    # 25 m is not a pedestrian-neighbour (> 20 m), the pedestrian at 9 m is
    assert count[0].tolist() == [1, 1]
    np.testing.assert_allclose(s[0, 0, :4], [25, 0, 1, 0])
    np.testing.assert_allclose(s[0, 1, :2], [9, 0])
    assert count[1].tolist() == [1, 1]  # car at 25: the car at 0; the pedestrian 16 m away
    assert count[2].tolist() == [0, 0]  # ped (0, 25): cars 25 / 35 m (> 20), ped 26.6 m (> 10)
    assert count[3].tolist() == [2, 0]  # ped (9, 0): cars 9 and 16 m; the ped 26.6 m away
    assert s[4].sum() == 0


# --- training and inference on the toy world -----------------------------------------------

_FAST = ["epochs=2", "batch_size=16", "lr=0.01", "log_every=1", "history_hidden=8",
         "edge_hidden=4", "attention_dim=4", "decoder_hidden=16", "future_hidden=4",
         "mlp_hidden=8", "threads=1"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    return make_toy_workspace(root / "W", scenes=2, frames=6, nsweeps=1, cars=4, pedestrians=3,
                              points_per_object=5, ground_points=10, seed=3)


@pytest.fixture(scope="module")
def toy_run(toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    res = train(make_config(_FAST), toy, out, progress=False)
    return out, res


def _weights(run):
    return torch.load(run / "checkpoints/last.pt", weights_only=True)["model"]


@pytest.mark.slow
def test_training_loss_goes_down_and_resume_continues_exactly(toy, toy_run, tmp_path):
    out, res = toy_run
    steps = 2 * math.ceil(res.train_agents / 16)
    assert res.epochs_done == 2 and not res.interrupted and res.global_step == steps
    log = read_table(out / "train_log.parquet").to_pylist()
    loss = [r["value"] for r in log if r["metric"] == "loss"]
    assert len(loss) == steps and np.mean(loss[-3:]) < np.mean(loss[:3])
    assert json.loads((out / "config.json").read_text())["method"] == "trajectron"
    # stopped at step 4, resumed: the same weights as the uninterrupted run
    part = tmp_path / "part"
    r1 = train(make_config(_FAST), toy, part, max_steps=4, progress=False)
    assert r1.global_step == 4 and r1.epochs_done == 0
    with pytest.raises(FdInputError, match="already holds a run"):
        train(make_config(_FAST), toy, part, progress=False)
    r2 = train(None, toy, part, resume=True, progress=False)
    assert r2.global_step == steps and r2.epochs_done == 2
    a, b = _weights(out), _weights(part)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    with pytest.raises(FdInputError, match="differs"):
        train(make_config(_FAST + ["seed=1"]), toy, part, resume=True, progress=False)


def _gt_detections(ws) -> pa.Table:
    b = read_table(ws / "gt_boxes")
    b = b.filter(pc.equal(b.column("step"), 0))
    t = read_table(ws / "gt_tracks").select(["sample_token", "instance_token", "class"])
    b = b.join(t, ["sample_token", "instance_token"]).sort_by(
        [("sample_token", "ascending"), ("instance_token", "ascending")])
    n = b.num_rows
    rng = np.random.default_rng(0)
    cols = {"method": pa.array(["gt"] * n), "detection_id": pa.array(np.arange(n)),
            "score": pa.array(rng.uniform(0.3, 1.0, n))}
    return pa.table({c: cols[c] if c in cols else b.column(c) for c in DETECTIONS.names})


def test_infer_on_tracks_k_distinct_ranked_step0_is_the_detection(toy, toy_run, tmp_path):
    run, _ = toy_run
    det = _gt_detections(toy)
    write_parquet_atomic(det, toy / "detections" / "gt.parquet")
    path, tracks, _ = write_tracks(toy, "gt", split="train", method="gt")
    res = infer(run, toy, path, tmp_path / "p.parquet", split="train", k=5)
    p = read_table(res.path)
    n = tracks.num_rows
    assert res.agents == n and res.hypotheses == 5 and p.num_rows == n * 5 * 7
    assert p.column("method")[0].as_py() == "gt+trajectron"
    df = p.to_pandas().sort_values(["sample_token", "detection_id", "hypothesis", "step"])
    d = det.to_pandas().set_index(["sample_token", "detection_id"])
    s0 = df[df.step == 0].set_index(["sample_token", "detection_id"])
    for c in ("x_m", "y_m", "z_m", "yaw_rad", "vx_mps", "vy_mps"):
        np.testing.assert_allclose(s0[c].to_numpy(), d.loc[s0.index, c].to_numpy())
    xy = df[["x_m", "y_m"]].to_numpy().reshape(n, 5, 7, 2)
    for i in range(5):
        for j in range(i):
            assert (np.abs(xy[:, i, 1:] - xy[:, j, 1:]).max(axis=(1, 2)) > 0).all()
    fs = df.forecast_score.to_numpy().reshape(n, 5, 7)[:, :, 0]
    ds = df.detection_score.to_numpy().reshape(n, 5, 7)[:, 0, 0]
    np.testing.assert_allclose(fs[:, 0], ds)
    assert (np.diff(fs, axis=1) <= 0).all() and (fs[:, 1:] < fs[:, :1]).all()
    # the predictions cover every sample of the split; the JSON beside records the rule
    assert json.loads(res.path.with_suffix(".json").read_text())["k"] == 5
    # K = 1: hypothesis 0 only, the same as hypothesis 0 of K = 5
    r1 = infer(run, toy, path, tmp_path / "p1.parquet", split="train", k=1)
    p1 = read_table(r1.path).to_pandas().sort_values(["sample_token", "detection_id", "step"])
    np.testing.assert_allclose(p1[["x_m", "y_m"]].to_numpy().reshape(n, 7, 2), xy[:, 0])


def test_single_frame_track_gets_a_forecast(toy, toy_run, tmp_path):
    run, _ = toy_run
    det = _gt_detections(toy).slice(0, 1)
    extra = {"track_id": pa.array([0]), "track_index": pa.array([0], pa.int32()),
             "age_frames": pa.array([0], pa.int32()), "gap_frames": pa.array([0], pa.int16())}
    one = pa.table({**{c: det.column(c) for c in DETECTIONS.names}, **extra}).cast(TRACKS)
    write_parquet_atomic(one, tmp_path / "one.parquet")
    res = infer(run, toy, tmp_path / "one.parquet", tmp_path / "p.parquet", split=None, k=5)
    p = read_table(res.path).to_pandas()
    assert len(p) == 5 * 7 and np.isfinite(p[["x_m", "y_m", "yaw_rad"]].to_numpy()).all()
    v = np.hypot(det.column("vx_mps")[0].as_py(), det.column("vy_mps")[0].as_py())
    moved = np.hypot(*(p[p.step == 6][["x_m", "y_m"]].to_numpy()[0]
                       - p[p.step == 0][["x_m", "y_m"]].to_numpy()[0]))
    assert moved > 0 or v == 0


def test_bad_input_is_one_fdinputerror(toy, toy_run, tmp_path):
    run, _ = toy_run
    out = tmp_path / "p.parquet"
    with pytest.raises(FdInputError, match="not found"):
        infer(run, toy, "no-such-tracks", out, split="train")
    write_parquet_atomic(_gt_detections(toy), tmp_path / "det.parquet")
    with pytest.raises(FdInputError, match="missing column"):  # a detections table, no tracks
        infer(run, toy, tmp_path / "det.parquet", out, split="train")
    other = tmp_path / "other_run"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"config_version": 1, "method": "futuredet"}))
    with pytest.raises(FdInputError, match="not 'trajectron'") as exc:
        infer(other, toy, "no-such-tracks", out)
    assert "\n" not in str(exc.value)
    with pytest.raises(FdInputError, match="unknown"):
        make_config(["no_such_key=1"])
    rec = config_to_json(make_config())
    rec["train"]["stale"] = 1
    with pytest.raises(FdInputError, match="unknown key 'train.stale'"):
        config_from_json(rec)
    assert not out.exists()


def test_drop_parked_switch(toy):
    from pipeline.workspace import Workspace
    ws = Workspace(toy)
    args = (ws.read("samples"), ws.read("gt_tracks"), ws.read("gt_boxes"), "train")
    kept, dropped = gt_agents(*args), gt_agents(*args, drop_parked=True)
    sub = ws.read("gt_tracks").to_pandas()
    parked = ((sub["class"] == "car") & (sub["subclass"] == "static")).sum()
    assert len(kept) - len(dropped) == parked
    assert Trajectron(make_config()).x_dim > 0


def _random_batch(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    hist = torch.randn(n, 8, 5, generator=g)
    return {"hist": hist, "hist_mask": torch.ones(n, 8, dtype=torch.bool),
            "neigh": torch.randn(n, 8, 2, 6, generator=g).abs(),
            "fut": torch.randn(n, 6, 5, generator=g) * 3,
            "fut_mask": torch.ones(n, 6, dtype=torch.bool),
            "cls": torch.tensor([0, 1] * (n // 2) + [0] * (n % 2))}


def test_mixture_objective_with_one_latent_value_is_the_sampled_one():
    """With one value of z the mixture has one component of weight 1 and the Gumbel draw is
    that value: both objectives are the same function."""
    batch = _random_batch(6)
    losses = []
    for objective in ("mixture", "sample"):
        torch.manual_seed(0)
        model = Trajectron(make_config(["latent_values=1", f"objective={objective}"]))
        loss, parts = model.loss(batch, torch.Generator().manual_seed(1))
        assert parts["kl"] == pytest.approx(0.0, abs=1e-6)
        assert parts["mi_p"] == pytest.approx(0.0, abs=1e-6)
        losses.append(float(loss.detach()))
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)


def test_mixture_nll_is_the_log_sum_of_the_components_under_q():
    """The mixture NLL, recomputed from each value of z decoded alone."""
    from trajectron.model import base_control, gaussian_nll

    torch.manual_seed(0)
    cfg = make_config(["latent_values=3", "kl_weight=0", "mutual_info_weight=0",
                       "free_bits=0"])
    model = Trajectron(cfg).eval()  # no dropout: the recomputation below has none
    torch.nn.init.normal_(model.heading_init.weight)  # a heading offset that is not 0
    batch = _random_batch(4, seed=2)
    loss, parts = model.loss(batch)
    x = model.encode(batch["hist"], batch["hist_mask"], batch["neigh"], batch["cls"])
    logq = torch.log_softmax(model.q_logits(x, batch["fut"]), -1)
    theta0 = model.initial_heading(x, batch["cls"])
    assert float(theta0[batch["cls"] == 0].detach().abs().min()) > 0.01
    per_z = []
    for j in range(3):
        z = torch.nn.functional.one_hot(torch.full((4,), j), 3).float()
        mean, log_std = model.decode(x, z, 6, base=base_control(batch["hist"], batch["cls"]))
        out = integrate(mean, log_std, batch["cls"], batch["hist"][:, -1, 2], 0.5, 1e-3,
                        theta0=theta0)
        per_z.append(gaussian_nll(batch["fut"][..., :2], out["pos"], out["cov"]))  # (B, T)
    nll_z = torch.stack(per_z, 1)  # (B, Z, T)
    want = -torch.logsumexp(logq[:, :, None] - nll_z, 1).sum(1).mean()
    assert float(loss.detach()) == pytest.approx(float(want.detach()), rel=1e-5)
    assert parts["nll"] == pytest.approx(float(want.detach()), rel=1e-5)


def test_mutual_information_hand_cases():
    from trajectron.model import mutual_information

    two = torch.log(torch.tensor([[1.0, 1e-30], [1e-30, 1.0]]))
    assert float(mutual_information(two)) == pytest.approx(math.log(2), abs=1e-6)
    same = torch.log_softmax(torch.tensor([[0.3, 1.2, -0.5]] * 4), -1)
    assert float(mutual_information(same)) == pytest.approx(0.0, abs=1e-6)
    mixed = torch.log(torch.tensor([[0.5, 0.5], [1.0, 1e-30]]))  # H(0.75, 0.25) − 0.5 log 2
    h = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    assert float(mutual_information(mixed)) == pytest.approx(h - 0.5 * math.log(2), abs=1e-6)


def test_version_1_record_loads_with_the_objective_it_was_trained_with():
    rec = config_to_json(make_config())
    assert rec["config_version"] == 4 and rec["train"]["objective"] == "mixture"
    assert rec["data"]["history_velocity"] == "past"
    assert config_from_json(rec) == make_config()  # the round trip at version 4
    assert (rec["train"]["rnn_keep_prob"], rec["train"]["mlp_keep_prob"],
            rec["model"]["heading_offset"]) == (0.75, 0.9, True)  # the original's
    del rec["train"]["rnn_keep_prob"], rec["train"]["mlp_keep_prob"]
    del rec["model"]["heading_offset"]
    rec["config_version"] = 3  # version 3 runs: no dropout, no heading offset
    v3 = config_from_json(rec)
    assert (v3.train.rnn_keep_prob, v3.train.mlp_keep_prob, v3.model.heading_offset) \
        == (1.0, 1.0, False)
    assert v3.data.history_velocity.value == "past"
    del rec["data"]["history_velocity"]
    rec["config_version"] = 2  # version 2 runs were trained on central-difference velocities
    assert config_from_json(rec).data.history_velocity.value == "central"
    rec["config_version"] = 1
    del rec["train"]["objective"], rec["train"]["mutual_info_weight"]
    cfg = config_from_json(rec)
    assert cfg.train.objective.value == "sample" and cfg.train.mutual_info_weight == 0.0
    assert cfg.data.history_velocity.value == "central"
    assert (cfg.train.rnn_keep_prob, cfg.model.heading_offset) == (1.0, False)
    rec["config_version"] = 5
    with pytest.raises(FdInputError, match="config_version 5"):
        config_from_json(rec)
    with pytest.raises(FdInputError, match="choices: mixture, sample"):
        make_config(["objective=gumbel"])
    with pytest.raises(FdInputError, match="mutual_info_weight must be ≥ 0"):
        make_config(["mutual_info_weight=-1"])


# a loss that is a mean over agents (no batch-level I(x; z), no free-bits floor): two ranks
# each on half of every batch, gradients averaged, are the one-process step
# (no dropout: a rank draws the masks of its half, not the rows' masks of the whole batch;
# 5 values of z: with 25 some get ~0 weight under q, and AdamW turns their ~0 gradients' sum
# order into whole steps — a 1.1 % gap seen with the heading offset, 1e-6 with 5 values)
_LINEAR = _FAST + ["epochs=1", "mutual_info_weight=0", "free_bits=0", "rnn_keep_prob=1",
                   "mlp_keep_prob=1", "latent_values=5"]


def test_training_leaves_the_thread_count_as_it_found_it(toy, tmp_path):
    """`train.threads` holds for the training only: the caller's torch thread count is back
    afterwards, also when the training fails (a test worker left at 2 threads spun)."""
    before = torch.get_num_threads()
    other = 1 if before > 1 else 2
    seen = []
    real = trajectron_train.Trajectron

    def spy(cfg):
        seen.append(torch.get_num_threads())
        return real(cfg)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trajectron_train, "Trajectron", spy)
        train(make_config([*_FAST, f"threads={other}"]), toy, tmp_path / "a", max_steps=1,
              progress=False)
    assert seen == [other] and torch.get_num_threads() == before
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trajectron_train, "Trajectron", lambda cfg: 1 / 0)
        with pytest.raises(ZeroDivisionError):
            train(make_config([*_FAST, f"threads={other}"]), toy, tmp_path / "b",
                  progress=False)
    assert torch.get_num_threads() == before


def _ddp_worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    import os

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    r = train(make_config(_LINEAR), Path(data), Path(out), max_steps=3, progress=False)
    assert r.global_step == 3
    dist.destroy_process_group()


@pytest.mark.slow
def test_ddp_two_cpu_processes(toy, tmp_path):
    """Two ranks share each step's batch (8 agents each of 16): after 3 steps rank 0's
    checkpoint holds the weights of the same 3 steps in one process."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, str(toy), str(tmp_path / "ddp")),
                                nprocs=2, join=True)
    torch.set_num_threads(1)
    train(make_config(_LINEAR), toy, tmp_path / "one", max_steps=3, progress=False)
    ddp, one = (torch.load(tmp_path / r / "checkpoints/last.pt", weights_only=True)
                for r in ("ddp", "one"))
    assert ddp["position"]["global_step"] == one["position"]["global_step"] == 3
    torch.manual_seed(make_config(_LINEAR).train.seed)
    init = Trajectron(make_config(_LINEAR)).state_dict()

    def norm(a, b):
        return math.sqrt(sum(float(((a[k] - b[k]) ** 2).sum()) for k in b))

    # sums in another order move near-zero AdamW updates elementwise (up to 5e-4 seen), so
    # the runs are compared as whole: their gap against how far the weights moved
    moved, gap = norm(one["model"], init), norm(ddp["model"], one["model"])
    assert moved > 0.1 and gap < 0.01 * moved, (moved, gap)
    assert (tmp_path / "ddp/train_log.parquet").is_file()


def test_kl_anneal_and_logit_clip_schedules():
    """Trajectron++'s sigmoid schedules, by hand: β(400) = 0 + (100 − 0) · σ(0) = 50,
    β(0) = 100 σ(−100) ≈ 0, β(None) = 100 (validation); the clamp c(300) = 0.05 + 4.95 / 2.
    In the loss, β scales exactly the clamped KL term, and a clamp that binds changes p and q."""
    from trajectron.config import kl_weight_at, logit_clip_at, sigmoid_anneal

    on = make_config(["kl_weight=100", "kl_anneal=true", "z_logit_clip=true"])
    assert kl_weight_at(on.train, 400) == pytest.approx(50.0)
    assert kl_weight_at(on.train, 0) == pytest.approx(100 / (1 + math.exp(100)))
    assert kl_weight_at(on.train, None) == 100.0
    assert logit_clip_at(on.train, 300) == pytest.approx(0.05 + 4.95 / 2)
    assert logit_clip_at(on.train, None) is None and logit_clip_at(make_config().train, 5) is None
    assert kl_weight_at(make_config().train, 0) == 1.0
    assert sigmoid_anneal(1.0, 3.0, 10, 2.0, 12) == pytest.approx(1 + 2 / (1 + math.exp(-1)))
    batch = _random_batch(6, seed=4)
    torch.manual_seed(0)
    model = Trajectron(make_config(["kl_weight=100", "kl_anneal=true", "free_bits=0",
                                    "mutual_info_weight=0"])).eval()  # no dropout
    l_late, p_late = model.loss(batch, step=400)
    l_none, p_none = model.loss(batch)
    assert p_late["kl"] == pytest.approx(p_none["kl"])  # no clamp: the same KL
    assert float(l_none - l_late) == pytest.approx(50.0 * p_none["kl"], rel=1e-4)
    clipped = Trajectron(make_config(["z_logit_clip=true"])).eval()
    clipped.load_state_dict(model.state_dict())
    _, p_clip = clipped.loss(batch, step=0)  # c ≈ 0.05: p and q nearly uniform
    assert p_clip["kl"] < p_none["kl"] / 5
