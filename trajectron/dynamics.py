"""The forecaster's dynamics (Trajectron++'s unicycle for cars, single integrator for
pedestrians) and the Gaussian likelihood of its integrated positions; the formulas are in
`trajectron.model`'s module doc."""

from __future__ import annotations

import math

import torch

CAR, PEDESTRIAN = 0, 1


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
