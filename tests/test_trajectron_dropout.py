"""The forecaster's Trajectron++ regularisers of config version 4: dropout (train mode only,
masks from the step's generator) and the learned initial heading offset of the unicycle;
the old records' values; bad keep probabilities."""

from __future__ import annotations

import math

import pytest
import tiny
import torch

from pipeline.errors import FdInputError
from trajectron.config import config_from_json, config_to_json, make_config
from trajectron.model import Trajectron, dropout, integrate

_SMALL = ["history_hidden=8", "edge_hidden=4", "attention_dim=4", "decoder_hidden=16",
          "future_hidden=4", "mlp_hidden=8"]


def _batch(n: int = 8, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"hist": torch.randn(n, 8, 5, generator=g),
            "hist_mask": torch.ones(n, 8, dtype=torch.bool),
            "neigh": torch.randn(n, 8, 2, 6, generator=g).abs(),
            "fut": torch.randn(n, 6, 5, generator=g) * 3,
            "fut_mask": torch.ones(n, 6, dtype=torch.bool),
            "cls": torch.tensor([0, 1] * (n // 2))}


def _model(*overrides: str) -> Trajectron:
    torch.manual_seed(0)
    return Trajectron(make_config([*_SMALL, *overrides]))


def _forecast(model: Trajectron, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return model.forecast(b["hist"], b["hist_mask"], b["neigh"], b["cls"], 5, 6)


def _loss(model: Trajectron, b: dict[str, torch.Tensor], seed: int) -> float:
    return float(model.loss(b, torch.Generator().manual_seed(seed))[0].detach())


def test_dropout_hand_case():
    """Kept elements are scaled by 1 / keep, the others 0; the kept fraction is keep (10,000
    draws: 0.75 ± 4.4 σ, σ = 0.0043); eval mode or keep = 1 is the identity."""
    t = torch.ones(10_000)
    out = dropout(t, 0.75, True, torch.Generator().manual_seed(3))
    kept = out > 0
    assert torch.equal(out[kept], torch.full_like(out[kept], 1 / 0.75))
    assert abs(float(kept.float().mean()) - 0.75) < 0.019
    again = dropout(t, 0.75, True, torch.Generator().manual_seed(3))
    assert torch.equal(out, again)  # the generator fixes the mask (exact resume)
    assert dropout(t, 0.75, False) is t and dropout(t, 1.0, True) is t


def test_eval_mode_is_deterministic_and_independent_of_the_keep_probabilities():
    b = _batch()
    ref = _model("rnn_keep_prob=1", "mlp_keep_prob=1").eval()
    want = _forecast(ref, b)
    for keep in (("0.75", "0.9"), ("0.2", "0.3")):
        m = _model(f"rnn_keep_prob={keep[0]}", f"mlp_keep_prob={keep[1]}")
        m.load_state_dict(ref.state_dict())
        m.eval()
        for _ in range(2):
            got = _forecast(m, b)
            for k in want:
                torch.testing.assert_close(got[k], want[k], rtol=0, atol=0)
        assert _loss(m, b, 1) == _loss(ref, b, 2)  # eval: no mask drawn, the seed is unused


def test_train_mode_with_keep_below_one_differs():
    """Train mode: keep < 1 changes the loss, the same generator seed gives the same loss, and
    keep = 1 in train mode is the eval-mode loss (the mixture objective draws nothing else)."""
    b = _batch()
    drop = _model()  # the defaults: the original's 0.75 / 0.9
    assert (drop.cfg.train.rnn_keep_prob, drop.cfg.train.mlp_keep_prob) == (0.75, 0.9)
    plain = _model("rnn_keep_prob=1", "mlp_keep_prob=1")
    plain.load_state_dict(drop.state_dict())
    assert drop.training and plain.training
    l_plain = _loss(plain, b, 1)
    assert _loss(plain, b, 2) == l_plain
    assert _loss(drop, b, 1) == _loss(drop, b, 1)
    assert _loss(drop, b, 1) != pytest.approx(l_plain, rel=1e-4)
    assert _loss(drop, b, 1) != pytest.approx(_loss(drop, b, 2), rel=1e-4)
    only_mlp = _model("rnn_keep_prob=1", "mlp_keep_prob=0.5")
    only_mlp.load_state_dict(drop.state_dict())
    assert _loss(only_mlp, b, 1) != pytest.approx(l_plain, rel=1e-4)
    assert _loss(plain.eval(), b, 1) == pytest.approx(l_plain, rel=1e-6)


def test_heading_offset_is_zero_at_init_learned_and_cars_only():
    b = _batch()
    on = _model()
    assert on.cfg.model.heading_offset
    assert float(on.heading_init.weight.detach().abs().sum()
                 + on.heading_init.bias.detach().abs().sum()) == 0
    off = _model("heading_offset=false")
    assert off.heading_init is None
    extra = set(on.state_dict()) - set(off.state_dict())
    assert extra == {"heading_init.weight", "heading_init.bias"}  # a version-3 run's keys load
    off.load_state_dict({k: v for k, v in on.state_dict().items() if k not in extra})
    on.eval()
    off.eval()
    a, c = _forecast(on, b), _forecast(off, b)
    for k in a:  # untrained, the offset is 0: the same forecasts as without it
        torch.testing.assert_close(a[k], c[k], rtol=0, atol=0)
    on.train()
    loss, _ = on.loss(b, torch.Generator().manual_seed(0))
    loss.backward()
    assert float(on.heading_init.bias.grad.abs()) > 0
    assert float(on.heading_init.weight.grad.abs().sum()) > 0
    with torch.no_grad():
        on.heading_init.bias.fill_(0.4)
    on.eval()
    x = on.encode(b["hist"], b["hist_mask"], b["neigh"], b["cls"])
    th = on.initial_heading(x, b["cls"])
    car = b["cls"] == 0
    torch.testing.assert_close(th[car], torch.full_like(th[car], math.tanh(0.4)))
    assert torch.equal(th[~car], torch.zeros_like(th[~car]))
    f = _forecast(on, b)  # a car's forecast heading starts from the offset
    assert not torch.allclose(f["pos"][car], a["pos"][car])
    torch.testing.assert_close(f["pos"][~car], a["pos"][~car], rtol=0, atol=0)


def test_unicycle_from_an_initial_heading_is_the_rotated_one():
    """Zero controls from heading θ0 = 0.3 at 2 m/s: the line at 0.3 rad, x_t = 2 · 0.5 t
    (cos 0.3, sin 0.3); with random controls, positions and covariances are those from 0
    rotated by θ0 (R m, R Σ Rᵀ), headings those from 0 plus θ0."""
    t6 = torch.arange(1, 7, dtype=torch.float32)
    v0, th0, cls = torch.tensor([2.0]), torch.tensor([0.3]), torch.tensor([0])
    zero = torch.zeros(1, 6, 2)
    out = integrate(zero, zero, cls, v0, 0.5, 1e-3, theta0=th0)
    want = torch.stack([t6 * math.cos(0.3), t6 * math.sin(0.3)], -1)[None]
    torch.testing.assert_close(out["pos"], want)
    torch.testing.assert_close(out["heading"], torch.full((1, 6), 0.3))
    g = torch.Generator().manual_seed(5)
    mean, log_std = torch.randn(1, 6, 2, generator=g) * 0.5, torch.randn(1, 6, 2, generator=g)
    rot = integrate(mean, log_std, cls, v0, 0.5, 0.0, theta0=th0)
    base = integrate(mean, log_std, cls, v0, 0.5, 0.0)
    c, s = math.cos(0.3), math.sin(0.3)
    r = torch.tensor([[c, -s], [s, c]])
    torch.testing.assert_close(rot["pos"], base["pos"] @ r.T, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(rot["cov"], r @ base["cov"] @ r.T, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(rot["heading"], base["heading"] + 0.3)


def test_old_records_load_without_dropout_or_offset():
    rec = config_to_json(make_config())
    assert rec["config_version"] == 4 and config_from_json(rec) == make_config()
    for section, key in (("train", "rnn_keep_prob"), ("train", "mlp_keep_prob"),
                         ("model", "heading_offset")):
        del rec[section][key]
    for version in (1, 2, 3):
        cfg = config_from_json(dict(rec, config_version=version))
        assert (cfg.train.rnn_keep_prob, cfg.train.mlp_keep_prob, cfg.model.heading_offset) \
            == (1.0, 1.0, False), version
    with pytest.raises(FdInputError, match="missing"):
        config_from_json(rec)  # version 4 without them: not silently filled


@pytest.mark.parametrize("setting", ["train.rnn_keep_prob=0", "train.mlp_keep_prob=1.5",
                                     "train.rnn_keep_prob=-0.2", "train.mlp_keep_prob=nan"])
def test_bad_keep_probability_is_one_line_exit_2(capfd, tmp_path, setting):
    out = tmp_path / "run"
    r = tiny.run_main(capfd, "train", "--config", "trajectron", "--data", tmp_path / "ws",
                      "--out", out, "--set", setting)
    assert r.returncode == 2, r
    assert r.stderr.startswith("fd: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert "keep_prob" in r.stderr and "(0, 1]" in r.stderr
    assert not out.exists()
