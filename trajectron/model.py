"""A Trajectron++-style CVAE forecaster (Salzmann et al. 2020) in plain torch.

Parts, with the paper's names (shapes: B agents, H history keyframes, T = 6 future steps):
- node history encoder: an LSTM over the agent's states (x, y, vx, vy, heading in its own
  frame, scaled, + a validity flag) → h_hist;
- edge encoders: one LSTM per edge type (car–car, car–pedestrian, pedestrian–car,
  pedestrian–pedestrian) over [agent state, summed neighbour states of that class]
  (`trajectron.history`), and additive attention over the agent's two edge types (query
  h_hist) → h_edge;
- x = [h_hist, h_edge, class embedding] (ONE model for both classes, with a class embedding;
  per-class edge encoders and per-class dynamics);
- dropout, training only, as the original's: each element of the history encoder's and every
  edge encoder's last output, of h_edge and of the future encoder's final states kept with
  probability `train.rnn_keep_prob` (its rnn_kwargs.dropout_keep_prob, 0.75), of the p / q
  MLPs' hidden layers with `train.mlp_keep_prob` (its MLP_dropout_keep_prob, 0.9), kept
  elements scaled by 1 / keep; the masks come from the step's generator (exact resume);
- p(z | x): an MLP to 25 logits; q(z | x, y): a bidirectional GRU future encoder over the true
  future states, then an MLP on [x, its final states]; z is discrete (25 values);
- decoder: a GRU cell (initial state from [x, z], input [x, z, previous mean control]) that
  emits per step a Gaussian control u_t ~ N(μ_t, diag σ_t²) (2 values), μ_t = base + the
  output (base = the current velocity for pedestrians, 0 for cars; also the first input),
  integrated by the
  class's dynamics with Δt = 0.5 s:
  * cars, unicycle: u = (acceleration a, yaw rate ω); speed v_t = v_{t−1} + a Δt, heading
    θ_t = θ_{t−1} + ω Δt, position by the exact integral of (v + a τ)(cos, sin)(θ + ω τ) over
    the step (so a = ω = 0 is constant velocity on a line, constant ω a circle of radius v/ω);
    initial (v, θ) = (forward speed of the current velocity, θ0) in the agent frame, θ0 =
    tanh(w·x + b) learned (`model.heading_offset`, the original's unicycle_initializer:
    its input also holds its initial heading, which in fd's agent frame is always 0; w, b
    zero-initialised here, torch's default there), θ0 = 0 (the box's heading) without it;
  * pedestrians, single integrator: u = velocity (vx, vy), p_t = p_{t−1} + u_t Δt.
  So every forecast is kinematically plausible (a car cannot move sideways).
- Loss (per agent, summed over steps t = 1 … T, mean over the batch), `train.objective`:
  * mixture (default, Trajectron++'s): every value of z decoded, each a component of a
    per-step mixture weighted by q(z | x, y):
      L = Σ_t −log Σ_z q(z|x,y) N(y_t; m_t(z), Σ_t(z)) + β · max(KL(q ‖ p), free_bits) − α · I_p
  * sample (version-1 runs): one z drawn from q by straight-through Gumbel-softmax:
      L = Σ_t −log N(y_t; m_t(z), Σ_t(z)) + β · max(KL(q ‖ p), free_bits) − α · I_p
  with I_p = `mutual_information` of p(z | x) over the batch (Trajectron++ adds it with α = 1
  so that p uses its values rather than collapsing onto one), y_t the true future position
  (agent frame, m), m_t(z) the position of z's mean controls integrated through the dynamics,
  and Σ_t(z) the 2×2 position covariance from linearised propagation of the control noise:
  the state s = (x, y, θ, v) covariance P_t = F P_{t−1} Fᵀ + G diag(σ_t²) Gᵀ (P_0 = 0), F, G
  the Jacobians of one Euler step at the mean state (unicycle: F = I + Δt [[0,0,−v sinθ,
  cosθ],[0,0,v cosθ, sinθ],0,0], G = [[Δt²/2 cosθ, −v Δt²/2 sinθ],[Δt²/2 sinθ, v Δt²/2 cosθ],
  [0, Δt],[Δt, 0]]; single integrator: F = I, G = Δt [[1,0],[0,1],0,0]),
  Σ_t = P_t[:2,:2] + floor·I.
What it is: map-free, closest to the original's nuScenes `int_ee` model (StanfordASL's
experiments/nuScenes/models/int_ee: edge encoding, unicycle / single-integrator dynamics, no
map encoding) without the ego node (the ego vehicle is not an agent). One Gaussian per z, as
`int_ee` (GMM_components 1), and, since config version 4, its dropout and learned initial
heading offset (defaults: the original's values; on the default world, two seeds, they
change forecasting AP by no more than training-seed noise: docs/results/tracking.md).
Differences from the original's method, kept as fd's choices:
- the KL weight is a constant `train.kl_weight` (1) with the free-bits floor `kl_min`; the
  original anneals it by a sigmoid from 0 to 100 (crossover 400 steps) and clamps the
  mean-zero latent logits during training (0.05 → 5, crossover 300 steps): both are options
  (`train.kl_anneal`, `train.z_logit_clip`), measured to lose most of the K = 5 gain on fd's
  840-step schedule, so off by default;
- no curvature oversampling (the original's node_freq_mult_train repeats a car whose scene
  path is > 1 m long and curved, length / chord − 1 > 0.1, 3 · ⌊seen / curved so far⌋
  times: on the default world's train split 35 of 1,168 cars, up to 243 times, 9× the car
  keyframes: the epoch, not the 840-step schedule, it was tuned with);
- no smoothing of the training trajectories (the original runs a kinematic-bicycle Kalman
  filter over nuScenes' annotated car boxes; a synthesized world's boxes are the agents'
  exact integrated positions, with nothing to filter);
- no rotation augmentation: its random rotation of a scene is the identity on fd's inputs and
  targets, which are in each agent's own frame (position and heading of its current box);
- no edge ramp-in / ramp-out (the original scales an edge's input by 0.25 … 1 over its first
  four steps and 1, 0 over its last two): a neighbour counts fully from the keyframe it is
  within the radius;
- the controls are not correlated (diagonal Gaussians);
- history: `data.history_steps` = 8 keyframes with the current one, 3.5 s (the original's
  maximum_history_length 8 is 8 steps before the current one, 4 s);
- the history's velocities are past-only (`data.history_velocity` = past, config version 3):
  backward differences of positions, as the original computes them after its fix of the
  central-difference leak (issues #26 / #40).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from trajectron.config import Config, LatentObjective, kl_weight_at, logit_clip_at
from trajectron.dynamics import (  # noqa: F401  (re-exported: the model's public names)
    CAR,
    PEDESTRIAN,
    gaussian_nll,
    integrate,
    single_integrator,
    unicycle,
)
from trajectron.history import NEIGH_DIM, STATE_DIM

_STATE_SCALE = (10.0, 10.0, 5.0, 5.0, 1.0)  # m, m, m/s, m/s, rad
_NEIGH_SCALE = (30.0, 30.0, 10.0, 10.0, 3.0, 3.0)


def base_control(hist: torch.Tensor, cls: torch.Tensor) -> torch.Tensor:
    """(B, 2) the control the decoder's outputs are added to (and its first input): the current
    velocity (agent frame) for pedestrians, 0 for cars — so a zero output is constant velocity
    for both classes (for cars through the unicycle's initial speed)."""
    v = hist[:, -1, 2:4]
    return torch.where((cls == PEDESTRIAN)[:, None], v, torch.zeros_like(v))


def mutual_information(logp: torch.Tensor) -> torch.Tensor:
    """I(x; z) of the batch's p(z | x): H(mean_b p(z | x_b)) − mean_b H(p(z | x_b)), nats.
    logp: (B, Z) log-probabilities → scalar."""
    p = logp.exp()
    marginal = p.mean(0)
    h_marginal = -(marginal * torch.log(marginal.clamp_min(1e-30))).sum()
    return h_marginal + (p * logp).sum(-1).mean()


def _mlp(n_in: int, n_hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, n_hidden), nn.ReLU(), nn.Linear(n_hidden, n_out))


def dropout(t: torch.Tensor, keep: float, training: bool,
            generator: torch.Generator | None = None) -> torch.Tensor:
    """Inverted dropout: in training each element is kept with probability `keep` and scaled
    by 1 / keep, else zeroed (as F.dropout with p = 1 − keep); the uniforms come from
    `generator` (CPU; None: torch's global one) so a resumed run draws the same masks. Not
    training or keep = 1: t itself."""
    if not training or keep >= 1.0:
        return t
    if generator is None:
        u = torch.rand(t.shape, dtype=t.dtype, device=t.device)
    else:
        u = torch.rand(t.shape, generator=generator, dtype=t.dtype).to(t.device)
    return t * (u < keep).to(t.dtype) / keep


class Trajectron(nn.Module):
    """See the module doc. Inputs are the `trajectron.history.Agents` arrays as tensors."""

    def __init__(self, cfg: Config):
        super().__init__()
        m = cfg.model
        self.cfg = cfg
        self.register_buffer("state_scale", torch.tensor(_STATE_SCALE), persistent=False)
        self.register_buffer("neigh_scale", torch.tensor(_NEIGH_SCALE), persistent=False)
        self.class_embedding = nn.Embedding(2, m.class_embedding)
        self.history_encoder = nn.LSTM(STATE_DIM + 1, m.history_hidden, batch_first=True)
        self.edge_encoders = nn.ModuleList(
            nn.LSTM(STATE_DIM + 1 + NEIGH_DIM, m.edge_hidden, batch_first=True) for _ in range(4))
        self.att_query = nn.Linear(m.history_hidden, m.attention_dim, bias=False)
        self.att_key = nn.Linear(m.edge_hidden, m.attention_dim)
        self.att_v = nn.Linear(m.attention_dim, 1, bias=False)
        x_dim = m.history_hidden + m.edge_hidden + m.class_embedding
        self.x_dim = x_dim
        self.p_z = _mlp(x_dim, m.mlp_hidden, m.latent_values)
        self.future_encoder = nn.GRU(STATE_DIM, m.future_hidden, batch_first=True,
                                     bidirectional=True)
        self.q_z = _mlp(x_dim + 2 * m.future_hidden, m.mlp_hidden, m.latent_values)
        self.decoder_init = nn.Linear(x_dim + m.latent_values, m.decoder_hidden)
        self.decoder = nn.GRUCell(x_dim + m.latent_values + 2, m.decoder_hidden)
        self.decoder_out = nn.Linear(m.decoder_hidden, 4)
        self.heading_init = None
        if m.heading_offset:  # the original's unicycle_initializer, zero-initialised
            self.heading_init = nn.Linear(x_dim, 1)
            nn.init.zeros_(self.heading_init.weight)
            nn.init.zeros_(self.heading_init.bias)

    def _rnn_drop(self, t: torch.Tensor, g: torch.Generator | None) -> torch.Tensor:
        return dropout(t, self.cfg.train.rnn_keep_prob, self.training, g)

    def _mlp_forward(self, mlp: nn.Sequential, inp: torch.Tensor,
                     g: torch.Generator | None) -> torch.Tensor:
        """mlp (Linear, ReLU, Linear) with `train.mlp_keep_prob` dropout on its hidden layer."""
        h = dropout(mlp[1](mlp[0](inp)), self.cfg.train.mlp_keep_prob, self.training, g)
        return mlp[2](h)

    def initial_heading(self, x: torch.Tensor, cls: torch.Tensor) -> torch.Tensor | None:
        """(B,) rad in the agent frame: tanh(w·x + b) for cars, 0 for pedestrians; None without
        `model.heading_offset` (the box's heading)."""
        if self.heading_init is None:
            return None
        off = torch.tanh(self.heading_init(x).squeeze(-1))
        return torch.where(cls == CAR, off, torch.zeros_like(off))

    def p_logits(self, x: torch.Tensor, g: torch.Generator | None = None) -> torch.Tensor:
        return self._mlp_forward(self.p_z, x, g)

    def encode(self, hist: torch.Tensor, hist_mask: torch.Tensor, neigh: torch.Tensor,
               cls: torch.Tensor, g: torch.Generator | None = None) -> torch.Tensor:
        """hist (B, H, 5), hist_mask (B, H) bool, neigh (B, H, 2, 6), cls (B,) → x (B, x_dim).
        In training, `train.rnn_keep_prob` dropout (masks from g) on the history encoder's
        and each edge encoder's last output and on the attention-combined edges, as the
        original."""
        flag = hist_mask.to(hist.dtype)[..., None]
        h_in = torch.cat([hist / self.state_scale, flag], -1)
        _, (h_hist, _) = self.history_encoder(h_in)
        h_hist = self._rnn_drop(h_hist[-1], g)
        n_in = neigh / self.neigh_scale
        n_in = torch.sign(n_in) * torch.log1p(n_in.abs())  # sums of many neighbours: compress
        b = hist.shape[0]
        edges = hist.new_zeros(b, 2, self.cfg.model.edge_hidden)
        for c in (CAR, PEDESTRIAN):
            idx = torch.nonzero(cls == c).squeeze(1)
            if idx.numel() == 0:
                continue
            for n in (CAR, PEDESTRIAN):
                inp = torch.cat([h_in[idx], n_in[idx, :, n]], -1)
                _, (h, _) = self.edge_encoders[2 * c + n](inp)
                edges = edges.index_put((idx, torch.full_like(idx, n)),
                                        self._rnn_drop(h[-1], g))
        score = self.att_v(torch.tanh(self.att_query(h_hist)[:, None] + self.att_key(edges)))
        alpha = torch.softmax(score, 1)  # (B, 2, 1) over edge types
        h_edge = self._rnn_drop((alpha * edges).sum(1), g)
        return torch.cat([h_hist, h_edge, self.class_embedding(cls)], -1)

    def q_logits(self, x: torch.Tensor, fut: torch.Tensor,
                 g: torch.Generator | None = None) -> torch.Tensor:
        _, h = self.future_encoder(fut / self.state_scale)  # h: (2, B, Hf)
        h = self._rnn_drop(torch.cat([h[0], h[1]], -1), g)
        return self._mlp_forward(self.q_z, torch.cat([x, h], -1), g)

    def decode(self, x: torch.Tensor, z: torch.Tensor, steps: int, k: int = 1,
               base: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, x_dim), z (B·k, Z) one-hot (or relaxed; agent b's k values at rows b·k …
        b·k + k − 1), base (B, 2) `base_control` (0 if None) → control mean, log-std
        (B·k, T, 2). The mean control is base + the network's output; the first input is base.

        The GRU cell's input [x, z, u] is split by columns of its weights, so the x part is
        projected once per agent (not per value of z, not per step): the same function as
        `nn.GRUCell` on the concatenated input, several times fewer multiply-adds."""
        m = self.cfg.model
        nx, nz = x.shape[1], z.shape[1]
        w_init = self.decoder_init.weight
        h = torch.tanh((F.linear(x, w_init[:, :nx], self.decoder_init.bias)
                        ).repeat_interleave(k, 0) + z @ w_init[:, nx:].t())
        cell = self.decoder
        w_ih = cell.weight_ih
        gi_const = F.linear(x, w_ih[:, :nx], cell.bias_ih).repeat_interleave(k, 0) \
            + z @ w_ih[:, nx:nx + nz].t()
        w_u = w_ih[:, nx + nz:]
        base = x.new_zeros(z.shape[0], 2) if base is None else base.repeat_interleave(k, 0)
        u = base
        means, logs = [], []
        for _ in range(steps):
            gi = gi_const + u @ w_u.t()
            gh = F.linear(h, cell.weight_hh, cell.bias_hh)
            i_r, i_z, i_n = gi.chunk(3, 1)
            h_r, h_z, h_n = gh.chunk(3, 1)
            r = torch.sigmoid(i_r + h_r)
            zz = torch.sigmoid(i_z + h_z)
            h = (1 - zz) * torch.tanh(i_n + r * h_n) + zz * h
            out = self.decoder_out(h)
            u = base + out[:, :2]
            means.append(u)
            logs.append(out[:, 2:].clamp(m.min_log_std, m.max_log_std))
        return torch.stack(means, 1), torch.stack(logs, 1)

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                step: int | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """`loss` (the call DistributedDataParallel wraps)."""
        return self.loss(batch, generator, step)

    def loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
             step: int | None = None) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss (module doc) on a batch of Agents tensors (hist, hist_mask, neigh,
        fut, fut_mask, cls); Gumbel noise (objective = sample) drawn from `generator`.
        step: the optimizer step, for `train.kl_anneal` / `train.z_logit_clip` (None: the
        final β and no clamp, as in validation). Dropout (train mode only) draws its masks
        from `generator` too."""
        tc = self.cfg.train
        hist, cls, fut = batch["hist"], batch["cls"], batch["fut"]
        x = self.encode(hist, batch["hist_mask"], batch["neigh"], cls, generator)
        clip = logit_clip_at(tc, step)

        def clipped(logits: torch.Tensor) -> torch.Tensor:
            if clip is None:
                return logits
            return (logits - logits.mean(-1, keepdim=True)).clamp(-clip, clip)

        logp = torch.log_softmax(clipped(self.p_logits(x, generator)), -1)
        logq = torch.log_softmax(clipped(self.q_logits(x, fut, generator)), -1)
        b, nz, steps = x.shape[0], logq.shape[-1], fut.shape[1]
        base = base_control(hist, cls)
        dt, floor = self.cfg.data.step_dt_s, self.cfg.model.position_var_floor_m2
        theta0 = self.initial_heading(x, cls)
        if tc.objective is LatentObjective.MIXTURE:
            z = torch.eye(nz, dtype=x.dtype, device=x.device).repeat(b, 1)  # (B·Z, Z)
            mean, log_std = self.decode(x, z, steps, nz, base)
            out = integrate(mean, log_std, cls.repeat_interleave(nz),
                            hist[:, -1, 2].repeat_interleave(nz), dt, floor,
                            theta0=None if theta0 is None else theta0.repeat_interleave(nz))
            nll_z = gaussian_nll(fut[..., :2].repeat_interleave(nz, 0), out["pos"],
                                 out["cov"]).reshape(b, nz, steps)
            nll_t = -torch.logsumexp(logq[:, :, None] - nll_z, 1)  # (B, T)
            pos_q = out["pos"].reshape(b, nz, steps, 2)[torch.arange(b), logq.argmax(-1)]
        else:
            u = torch.rand(logq.shape, generator=generator, dtype=logq.dtype).to(logq.device)
            g = -torch.log(-torch.log(u.clamp(1e-10, 1 - 1e-7)))
            soft = torch.softmax((logq + g) / tc.gumbel_tau, -1)
            hard = F.one_hot(soft.argmax(-1), nz).to(soft.dtype)
            z = hard - soft.detach() + soft  # straight-through
            mean, log_std = self.decode(x, z, steps, base=base)
            out = integrate(mean, log_std, cls, hist[:, -1, 2], dt, floor, theta0=theta0)
            nll_t = gaussian_nll(fut[..., :2], out["pos"], out["cov"])
            pos_q = out["pos"]
        nll = (nll_t * batch["fut_mask"].to(nll_t.dtype)).sum(1).mean()
        kl = (logq.exp() * (logq - logp)).sum(-1).mean()
        mi = mutual_information(logp)
        beta = kl_weight_at(tc, step)
        loss = nll + beta * torch.clamp(kl, min=tc.free_bits) - tc.mutual_info_weight * mi
        with torch.no_grad():
            fde = torch.linalg.norm(pos_q[:, -1] - fut[:, -1, :2], dim=-1).mean()
        return loss, {"loss": float(loss.detach()), "nll": float(nll.detach()),
                      "kl": float(kl.detach()), "mi_p": float(mi.detach()),
                      "fde_q_m": float(fde)}

    @torch.no_grad()
    def forecast(self, hist: torch.Tensor, hist_mask: torch.Tensor, neigh: torch.Tensor,
                 cls: torch.Tensor, k: int, steps: int) -> dict[str, torch.Tensor]:
        """The k most likely modes of p(z | x), each decoded with its mean controls.
        Returns pos (B, k, T, 2), heading (B, k, T), vel (B, k, T, 2) in the agent frame and
        prob (B, k) = p(z_j | x), descending."""
        x = self.encode(hist, hist_mask, neigh, cls)
        probs = torch.softmax(self.p_logits(x), -1)
        k = min(k, probs.shape[-1])
        top, idx = probs.topk(k, -1)
        b = x.shape[0]
        z = F.one_hot(idx.reshape(-1), probs.shape[-1]).to(x.dtype)
        mean, log_std = self.decode(x, z, steps, k, base_control(hist, cls))
        theta0 = self.initial_heading(x, cls)
        out = integrate(mean, log_std, cls.repeat_interleave(k),
                        hist[:, -1, 2].repeat_interleave(k), self.cfg.data.step_dt_s,
                        self.cfg.model.position_var_floor_m2, with_cov=False,
                        theta0=None if theta0 is None else theta0.repeat_interleave(k))
        return {"pos": out["pos"].reshape(b, k, steps, 2),
                "heading": out["heading"].reshape(b, k, steps),
                "vel": out["vel"].reshape(b, k, steps, 2), "prob": top}
