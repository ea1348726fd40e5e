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
    initial (v, θ) = (forward speed of the current velocity, 0) in the agent frame;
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
`int_ee` (GMM_components 1). Differences from the original's method, kept as fd's choices:
- the KL weight is a constant `train.kl_weight` (1) with the free-bits floor `kl_min`; the
  original anneals it by a sigmoid from 0 to 100 (crossover 400 steps) and clamps the
  mean-zero latent logits during training (0.05 → 5, crossover 300 steps);
- no dropout (the original: RNN keep 0.75, MLP keep 0.9), no edge ramp-in / ramp-out, no
  curvature oversampling (node_freq_mult_train), no rotation augmentation and no smoothing
  of the training trajectories;
- the unicycle starts from the box's heading (0 in the agent frame) without the original's
  learned initial heading offset, and the controls are not correlated (diagonal Gaussians);
- history: `data.history_steps` = 8 keyframes with the current one, 3.5 s (the original's
  maximum_history_length 8 is 8 steps before the current one, 4 s);
- the history's velocities are past-only (`data.history_velocity` = past, config version 3):
  backward differences of positions, as the original computes them after its fix of the
  central-difference leak (issues #26 / #40).
The KL schedule and clamp against fd's constant β were measured (docs/results/tracking.md: the
original's settings keep K = 1 and lose most of the K = 5 gain on fd's 840-step schedule).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from trajectron.config import Config, LatentObjective, kl_weight_at, logit_clip_at
from trajectron.history import NEIGH_DIM, STATE_DIM

CAR, PEDESTRIAN = 0, 1
_STATE_SCALE = (10.0, 10.0, 5.0, 5.0, 1.0)  # m, m, m/s, m/s, rad
_NEIGH_SCALE = (30.0, 30.0, 10.0, 10.0, 3.0, 3.0)


def unicycle(a: torch.Tensor, omega: torch.Tensor, v0: torch.Tensor, theta0: torch.Tensor,
             dt: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integrate unicycle controls from the origin. a, omega: (B, T) m/s², rad/s; v0, theta0:
    (B,). Returns positions (B, T, 2) m, headings (B, T) rad, speeds (B, T) m/s at the step
    ends; exact for controls constant over each step."""
    xs, hs, vs = [], [], []
    x = torch.zeros_like(v0)
    y = torch.zeros_like(v0)
    v, th = v0, theta0
    for t in range(a.shape[1]):
        at, wt = a[:, t], omega[:, t]
        th1 = th + wt * dt
        small = wt.abs() < 1e-3
        w = torch.where(small, torch.ones_like(wt), wt)
        s0, c0, s1, c1 = torch.sin(th), torch.cos(th), torch.sin(th1), torch.cos(th1)
        dx_arc = v * (s1 - s0) / w + at * (dt * s1 / w + (c1 - c0) / w ** 2)
        dy_arc = v * (c0 - c1) / w + at * (-dt * c1 / w + (s1 - s0) / w ** 2)
        dist = v * dt + 0.5 * at * dt * dt
        thm = th + 0.5 * wt * dt
        x = x + torch.where(small, dist * torch.cos(thm), dx_arc)
        y = y + torch.where(small, dist * torch.sin(thm), dy_arc)
        v, th = v + at * dt, th1
        xs.append(torch.stack([x, y], -1))
        hs.append(th)
        vs.append(v)
    return torch.stack(xs, 1), torch.stack(hs, 1), torch.stack(vs, 1)


def single_integrator(u: torch.Tensor, dt: float) -> torch.Tensor:
    """Velocities u (B, T, 2) m/s → positions (B, T, 2) m from the origin."""
    return torch.cumsum(u * dt, 1)


def integrate(mean: torch.Tensor, log_std: torch.Tensor, cls: torch.Tensor, v0: torch.Tensor,
              dt: float, var_floor: float, with_cov: bool = True,
              theta0: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Gaussian controls (B, T, 2) → position means (B, T, 2), covariances (B, T, 2, 2; only
    with_cov), headings (B, T) and velocities (B, T, 2) (agent frame), per class (module
    doc). theta0 (B,) rad: the unicycle's initial heading (None: 0, the box's)."""
    b, steps = mean.shape[:2]
    car = (cls == CAR)
    theta0 = torch.zeros_like(v0) if theta0 is None else theta0
    pos_u, head_u, speed_u = unicycle(mean[..., 0], mean[..., 1], v0, theta0, dt)
    pos_s = single_integrator(mean, dt)
    pos = torch.where(car[:, None, None], pos_u, pos_s)
    heading = torch.where(car[:, None], head_u, torch.zeros_like(head_u))
    vel_u = speed_u[..., None] * torch.stack([torch.cos(head_u), torch.sin(head_u)], -1)
    vel = torch.where(car[:, None, None], vel_u, mean)
    if not with_cov:
        return {"pos": pos, "heading": heading, "vel": vel}
    var = torch.exp(2 * log_std)
    # covariance propagation over s = (x, y, θ, v)
    P = mean.new_zeros(b, 4, 4)
    eye = torch.eye(4, dtype=mean.dtype, device=mean.device).expand(b, 4, 4)
    covs = []
    th_prev = theta0
    v_prev = v0
    carf = car.to(mean.dtype)
    for t in range(steps):
        c, s = torch.cos(th_prev) * carf, torch.sin(th_prev) * carf
        Fm = eye.clone()
        Fm[:, 0, 2] = -v_prev * dt * s
        Fm[:, 0, 3] = dt * c
        Fm[:, 1, 2] = v_prev * dt * c
        Fm[:, 1, 3] = dt * s
        G = mean.new_zeros(b, 4, 2)
        h = 0.5 * dt * dt
        G[:, 0, 0] = torch.where(car, h * c, torch.full_like(c, dt))
        G[:, 0, 1] = -v_prev * h * s
        G[:, 1, 0] = h * s
        G[:, 1, 1] = torch.where(car, v_prev * h * c, torch.full_like(c, dt))
        G[:, 2, 1] = dt * carf
        G[:, 3, 0] = dt * carf
        P = Fm @ P @ Fm.transpose(1, 2) + (G * var[:, t, None, :]) @ G.transpose(1, 2)
        covs.append(P[:, :2, :2])
        th_prev = head_u[:, t]
        v_prev = speed_u[:, t]
    cov = torch.stack(covs, 1) + var_floor * torch.eye(2, dtype=mean.dtype, device=mean.device)
    return {"pos": pos, "cov": cov, "heading": heading, "vel": vel}


def gaussian_nll(y: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """−log N(y; mean, cov) for 2-D points: y, mean (..., 2), cov (..., 2, 2) → (...)."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = (a * c - b * b).clamp_min(1e-12)
    dx, dy = (y - mean).unbind(-1)
    maha = (c * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    return 0.5 * maha + 0.5 * torch.log(det) + math.log(2 * math.pi)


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
