"""Kinematic bicycle model Phi and its inverse Phi^-1 (AdvDO appendix, "Differential dynamic model").

State s = (x, y, heading, speed) [..., 4]; controls u = (acceleration, curvature) [..., 2], each held
constant over one step of length dt (explicit Euler, as in the paper):

    v[t+1] = v[t] + a[t] dt,  theta[t+1] = theta[t] + v[t] kappa[t] dt,
    p[t+1] = p[t] + v[t] (cos, sin)(theta[t]) dt

Every function works on any leading dimensions (e.g. [B, N]) and is vectorised over time with cumulative
sums, so there is no Python loop over steps, scenes or agents. The backward rollout is the exact inverse
of one forward Euler step, so a trajectory integrated backward from its end state with the same controls
is the same trajectory (up to rounding).

Speed near zero: heading is undefined for a displacement shorter than `min_speed * dt`. `inverse` then
holds the last defined heading (or the next one, before the first defined heading, or `heading_fallback`
when no step moves) and sets the curvature of the step to 0, so the bicycle model does not turn on the
spot; the rollout of such controls reproduces every position to within 2 * min_speed * dt, but not a
heading change that happens while standing still. All gradients stay finite at zero speed.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

MIN_SPEED = 0.05  # m/s; below this a step counts as stationary (heading undefined)


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles mapped to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def unwrap(angle: Tensor, dim: int = -1) -> Tensor:
    """Remove 2 pi jumps along `dim` (like numpy.unwrap), differentiable."""
    first = angle.narrow(dim, 0, 1)
    steps = wrap_angle(torch.diff(angle, dim=dim))
    return torch.cat([first, first + torch.cumsum(steps, dim=dim)], dim=dim)


def rollout(s0: Tensor, controls: Tensor, dt: float) -> Tensor:
    """Forward integration from the first state: s0 [..., 4], controls [..., L, 2] -> states [..., L+1, 4]."""
    a, kappa = controls[..., 0], controls[..., 1]
    zero = torch.zeros_like(a[..., :1])
    v = s0[..., 3:4] + torch.cat([zero, torch.cumsum(a * dt, dim=-1)], dim=-1)  # [..., L+1]
    dtheta = v[..., :-1] * kappa * dt
    theta = s0[..., 2:3] + torch.cat([zero, torch.cumsum(dtheta, dim=-1)], dim=-1)
    step = torch.stack(
        [v[..., :-1] * torch.cos(theta[..., :-1]), v[..., :-1] * torch.sin(theta[..., :-1])], -1
    )
    pos = s0[..., None, :2] + torch.cat(
        [zero[..., None].expand(*zero.shape, 2), torch.cumsum(step * dt, -2)], -2
    )
    return torch.cat([pos, theta[..., None], v[..., None]], dim=-1)


def rollout_backward(s_end: Tensor, controls: Tensor, dt: float) -> Tensor:
    """Backward integration from the last state: s_end [..., 4], controls [..., L, 2] -> states [..., L+1, 4].

    Inverts each forward step exactly: v[t] = v[t+1] - a[t] dt, theta[t] = theta[t+1] - v[t] kappa[t] dt,
    p[t] = p[t+1] - v[t] (cos, sin)(theta[t]) dt.
    """
    a, kappa = controls[..., 0], controls[..., 1]
    zero = torch.zeros_like(a[..., :1])
    # suffix sums: quantity at t = end value minus the sum over steps t..L-1
    v = s_end[..., 3:4] - torch.cat([_suffix_sum(a * dt), zero], dim=-1)  # [..., L+1]
    dtheta = v[..., :-1] * kappa * dt
    theta = s_end[..., 2:3] - torch.cat([_suffix_sum(dtheta), zero], dim=-1)
    step = torch.stack(
        [v[..., :-1] * torch.cos(theta[..., :-1]), v[..., :-1] * torch.sin(theta[..., :-1])], -1
    )
    zero2 = torch.zeros_like(step[..., :1, :])
    pos = s_end[..., None, :2] - torch.cat([_suffix_sum(step * dt, dim=-2), zero2], dim=-2)
    return torch.cat([pos, theta[..., None], v[..., None]], dim=-1)


def _suffix_sum(x: Tensor, dim: int = -1) -> Tensor:
    return torch.flip(torch.cumsum(torch.flip(x, (dim,)), dim=dim), (dim,))


def _safe_norm(d: Tensor) -> Tensor:
    """||d|| over the last dim with a finite gradient at 0 (gradient 0 there)."""
    sq = (d * d).sum(-1)
    tiny = sq > 1e-12
    return torch.where(tiny, torch.sqrt(torch.where(tiny, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def inverse(
    positions: Tensor,
    dt: float,
    heading_fallback: Tensor | None = None,
    min_speed: float = MIN_SPEED,
) -> tuple[Tensor, Tensor]:
    """Phi^-1: positions [..., J, 2] (J >= 2, every step valid) -> states [..., J, 4], controls [..., J-1, 2].

    Speed and heading of step t come from the displacement p[t+1] - p[t] (atan2, unwrapped), so
    `rollout(states[..., 0, :], controls, dt)` reproduces the positions. The last state continues the
    last control (a and kappa of the final step repeat the previous step's). Stationary steps hold the
    heading and get curvature 0 (module docstring). `heading_fallback` [...] is the heading used when no
    step moves (default 0). Fill missing steps first (`interpolate_missing`).
    """
    j = positions.shape[-2]
    if j < 2:
        raise ValueError(f"inverse needs at least 2 positions, got {j}")
    d = positions[..., 1:, :] - positions[..., :-1, :]  # [..., J-1, 2]
    speed = _safe_norm(d) / dt  # [..., J-1]
    moving = speed > min_speed
    safe = torch.where(moving[..., None], d, torch.ones_like(d))
    raw = torch.atan2(safe[..., 1], safe[..., 0])
    # hold the last defined heading; before the first one use the first one; none at all: fallback
    steps = torch.arange(j - 1, device=positions.device).expand_as(moving)
    last = torch.where(moving, steps, torch.full_like(steps, -1)).cummax(dim=-1).values
    first = torch.where(moving, steps, torch.full_like(steps, j)).amin(dim=-1, keepdim=True)
    src = torch.where(last >= 0, last, first.expand_as(last)).clamp(max=j - 2)
    theta = torch.gather(raw, -1, src)
    any_moving = moving.any(dim=-1, keepdim=True)
    fallback = torch.zeros_like(theta[..., :1]) if heading_fallback is None else heading_fallback[..., None]
    theta = torch.where(any_moving, theta, fallback.to(theta.dtype).expand_as(theta))
    theta = unwrap(theta)
    # accelerations and curvatures of steps 0..J-3; the last step repeats the previous controls
    acc = torch.diff(speed, dim=-1) / dt  # [..., J-2]
    turn = torch.diff(theta, dim=-1)
    safe_speed = torch.where(moving[..., :-1], speed[..., :-1], torch.ones_like(speed[..., :-1]))
    kappa = torch.where(moving[..., :-1], turn / (safe_speed * dt), torch.zeros_like(turn))
    if j == 2:
        acc = torch.zeros_like(speed)
        kappa = torch.zeros_like(speed)
    else:
        acc = torch.cat([acc, acc[..., -1:]], dim=-1)
        kappa = torch.cat([kappa, kappa[..., -1:]], dim=-1)
    controls = torch.stack([acc, kappa], dim=-1)  # [..., J-1, 2]
    last_speed = speed[..., -1:] + acc[..., -1:] * dt
    last_theta = theta[..., -1:] + speed[..., -1:] * kappa[..., -1:] * dt
    states = torch.cat(
        [
            positions,
            torch.cat([theta, last_theta], dim=-1)[..., None],
            torch.cat([speed, last_speed], dim=-1)[..., None],
        ],
        dim=-1,
    )
    return states, controls


def interpolate_missing(positions: Tensor, mask: Tensor) -> Tensor:
    """Fill unobserved steps of positions [..., H, 2] (mask [..., H] bool) by linear interpolation in time.

    Before the first / after the last observed step the motion between the two nearest observed steps is
    extrapolated linearly (constant velocity); one observed step is held; no observed step gives zeros.
    Differentiable w.r.t. the observed positions.
    """
    h = positions.shape[-2]
    t = torch.arange(h, device=positions.device, dtype=positions.dtype)
    idx = torch.arange(h, device=positions.device).expand_as(mask)
    big = torch.full_like(idx, h)
    prev = torch.where(mask, idx, torch.full_like(idx, -1)).cummax(-1).values  # last observed <= t
    nxt = torch.flip(torch.flip(torch.where(mask, idx, big), (-1,)).cummin(-1).values, (-1,))  # first >= t
    count = mask.sum(-1, keepdim=True)
    first = torch.where(mask, idx, big).amin(-1, keepdim=True).expand_as(idx)
    last = torch.where(mask, idx, torch.full_like(idx, -1)).amax(-1, keepdim=True).expand_as(idx)
    second = torch.where(mask & (idx > first), idx, big).amin(-1, keepdim=True).expand_as(idx)
    before_last = torch.where(mask & (idx < last), idx, torch.full_like(idx, -1)).amax(-1, keepdim=True)
    before_last = before_last.expand_as(idx)
    # segment end points (i0, i1) for every step: inside -> (prev, next), leading -> (first, second),
    # trailing -> (before_last, last)
    i0 = torch.where(prev < 0, first, torch.where(nxt >= h, before_last, prev))
    i1 = torch.where(prev < 0, second, torch.where(nxt >= h, last, nxt))
    two = count >= 2
    i0 = torch.where(two, i0, first).clamp(0, h - 1)
    i1 = torch.where(two, i1, first).clamp(0, h - 1)
    p0 = torch.gather(positions, -2, i0[..., None].expand(*i0.shape, 2))
    p1 = torch.gather(positions, -2, i1[..., None].expand(*i1.shape, 2))
    span = (i1 - i0).to(positions.dtype)
    w = torch.where(span > 0, (t - i0.to(positions.dtype)) / span.clamp(min=1), torch.zeros_like(span))
    filled = p0 + w[..., None] * (p1 - p0)
    filled = torch.where(mask[..., None], positions, filled)
    return torch.where(count[..., None] > 0, filled, torch.zeros_like(filled))


@functools.lru_cache(maxsize=32)
def _spline_weights(h: int, factor: int) -> Tensor:
    """[J, H] linear map from H uniformly spaced knots to the (H - 1) * factor + 1 dense spline values."""
    eye = torch.eye(h, dtype=torch.float64)
    if h == 2:
        m = torch.zeros(2, 2, dtype=torch.float64)
    else:
        a = torch.zeros(h, h, dtype=torch.float64)
        rhs = torch.zeros(h, h, dtype=torch.float64)
        for i in range(1, h - 1):  # C2 continuity at interior knots (unit spacing)
            a[i, i - 1 : i + 2] = torch.tensor([1.0, 4.0, 1.0], dtype=torch.float64)
            rhs[i] = 6 * (eye[i - 1] - 2 * eye[i] + eye[i + 1])
        if h == 3:  # one parabola through the three knots
            a[0, :2] = torch.tensor([1.0, -1.0], dtype=torch.float64)
            a[2, 1:] = torch.tensor([-1.0, 1.0], dtype=torch.float64)
        else:  # not-a-knot: third derivative continuous at the second and second-to-last knots
            a[0, :3] = torch.tensor([1.0, -2.0, 1.0], dtype=torch.float64)
            a[-1, -3:] = torch.tensor([1.0, -2.0, 1.0], dtype=torch.float64)
        m = torch.linalg.solve(a, rhs)  # [H, H]: second derivatives per unit knot value
    j = (h - 1) * factor + 1
    seg = torch.clamp(torch.arange(j) // factor, max=h - 2)
    s = (torch.arange(j, dtype=torch.float64) / factor - seg)[:, None]
    return (
        (1 - s) * eye[seg]
        + s * eye[seg + 1]
        + ((1 - s) ** 3 - (1 - s)) * m[seg] / 6
        + (s**3 - s) * m[seg + 1] / 6
    )


def upsample(positions: Tensor, factor: int) -> Tensor:
    """Not-a-knot cubic spline through uniformly spaced positions [..., H, 2] -> [..., (H-1)f+1, 2].

    Passes through every input point (dense index k * factor) with continuous velocity and acceleration
    (for H = 4 it is the single cubic through the four points), so the accelerations and curvatures that
    Phi^-1 reads off it are smooth instead of the spikes at the knots of linear interpolation.
    """
    h = positions.shape[-2]
    if h < 2 or factor == 1:
        return positions
    w = _spline_weights(h, factor).to(device=positions.device, dtype=positions.dtype)
    return torch.einsum("jh,...hc->...jc", w, positions)
