"""Stage 1 of AdvDO: dense, dynamically feasible reconstruction of sparsely observed histories.

positions [..., H, 2] at the data rate dt -> a dense bicycle-model trajectory with (H - 1) * f + 1 states
at dt / f that passes (nearly) through the observed points:

1. missing steps are filled by linear interpolation (they are masked out of the fit below);
2. the filled points are upsampled by a not-a-knot cubic spline, which passes through them with
   continuous velocity and acceleration (linear interpolation, as in the authors' code, piles each speed
   change into one dense step and yields 10 m/s^2 spikes);
3. Phi^-1 of the dense path gives the initial state s0 and zero-order-held controls (one per dense step);
4. ONE Adam optimiser refines s0 and the controls for `steps` steps on
   MSE(observed points, rollout at the observation times) + dyn_weight * l_dyn(integrated states),
   keeping per agent the iterate with the lowest loss. The controls are not clamped here (the attack
   projects them); `advdo.realism.bounded_fit` is the hard-bounded fit.

Everything is batched over the leading dims; agents are independent (the loss is a sum over agents).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from advdo.bounds import PhysicalBounds
from advdo.dynamics import interpolate_missing, inverse, rollout, upsample
from advdo.losses import l_dyn

# Parameter scales: Adam steps are ~lr in these units (m/s^2, 1/m; m, m, rad, m/s).
CONTROL_SCALE = (1.0, 0.02)
STATE_SCALE = (0.2, 0.2, 0.05, 0.5)


def require_grad_mode(where: str) -> None:
    if torch.is_inference_mode_enabled():
        raise RuntimeError(
            f"{where} needs autograd but runs under torch.inference_mode; build the Lightning Trainer with "
            "inference_mode=False (trainer.inference_mode=false) to run attacks in validate/test"
        )


@dataclass(frozen=True)
class Reconstruction:
    states: Tensor  # [..., J, 4] dense (x, y, heading, speed), J = (H - 1) * factor + 1
    controls: Tensor  # [..., J-1, 2] (acceleration, curvature), zero-order held over dense_dt
    dense_dt: float
    factor: int
    fit_error: Tensor  # [...] max distance (m) between the dense path and the observed points
    mean_error: Tensor  # [...] mean distance (m) at the observed points

    def at_observations(self) -> Tensor:
        """Dense states sampled at the observation times [..., H, 4]."""
        return self.states[..., :: self.factor, :]


def observation_error(states: Tensor, positions: Tensor, mask: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """(max, mean) distance [...] between dense states [..., J, 4] at the observation times and positions."""
    dist = (states[..., ::factor, :2] - positions).norm(dim=-1)
    m = mask.to(dist.dtype)
    mean = (dist * m).sum(-1) / m.sum(-1).clamp(min=1)
    return torch.where(mask, dist, torch.zeros_like(dist)).amax(-1), mean


def initial_guess(
    positions: Tensor, mask: Tensor, dt: float, factor: int, heading: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Interpolation + Phi^-1: (s0 [..., 4], controls [..., J-1, 2]) at dense step dt / factor."""
    if factor < 1:
        raise ValueError(f"reconstruction.factor must be >= 1, got {factor}")
    if positions.shape[-2] < 2:
        raise ValueError("reconstruction needs histories of at least 2 steps")
    dense = upsample(interpolate_missing(positions, mask), factor)
    fallback = None
    if heading is not None:
        steps = torch.arange(mask.shape[-1], device=mask.device)
        last = torch.where(mask, steps, torch.zeros_like(steps)).amax(-1, keepdim=True)
        fallback = torch.gather(heading, -1, last).squeeze(-1)
    states, controls = inverse(dense, dt / factor, heading_fallback=fallback)
    return states[..., 0, :], controls


def reconstruct(
    positions: Tensor,
    mask: Tensor,
    dt: float,
    factor: int = 5,
    steps: int = 5,
    lr: float = 0.02,
    dyn_weight: float = 1.0,
    bounds: PhysicalBounds | None = None,
    heading: Tensor | None = None,
) -> Reconstruction:
    """Dense reconstruction of positions [..., H, 2] observed where mask [..., H] (module docstring).

    `heading` [..., H] (optional) only supplies the heading of agents that never move.
    """
    require_grad_mode("reconstruct")
    bounds = bounds or PhysicalBounds()
    positions, mask = positions.detach(), mask.bool()
    if heading is not None:
        heading = heading.detach()
    dense_dt = dt / factor
    s0, controls = initial_guess(positions, mask, dt, factor, heading)
    c_scale = positions.new_tensor(CONTROL_SCALE)
    s_scale = positions.new_tensor(STATE_SCALE)
    z_u = (controls / c_scale).clone().requires_grad_(True)
    z_s = (s0 / s_scale).clone().requires_grad_(True)
    m = mask.to(positions.dtype)
    count = m.sum(-1).clamp(min=1)

    def evaluate(zu: Tensor, zs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        u = zu * c_scale
        states = rollout(zs * s_scale, u, dense_dt)
        sq = ((states[..., ::factor, :2] - positions) ** 2).sum(-1)
        loss = (sq * m).sum(-1) / count + dyn_weight * l_dyn(states, u, dense_dt, bounds)
        return loss, states, u

    with torch.enable_grad():
        optimizer = torch.optim.Adam([z_u, z_s], lr=lr)
        best_loss, best_states, best_u = (t.detach() for t in evaluate(z_u, z_s))
        for _ in range(steps):
            optimizer.zero_grad(set_to_none=True)
            loss, _, _ = evaluate(z_u, z_s)
            loss.sum().backward()
            optimizer.step()
            with torch.no_grad():
                loss, states, u = evaluate(z_u, z_s)
                better = loss < best_loss
                best_loss = torch.where(better, loss, best_loss)
                best_states = torch.where(better[..., None, None], states, best_states)
                best_u = torch.where(better[..., None, None], u, best_u)
    fit, mean = observation_error(best_states, positions, mask, factor)
    return Reconstruction(best_states, best_u, dense_dt, factor, fit, mean)
