"""Constant-velocity baseline: extrapolates the last observed displacement; no parameters."""

from __future__ import annotations

import torch
from torch import Tensor

from data.batch import SceneBatch
from models.base import Prediction, Predictor


def last_velocity(batch: SceneBatch) -> Tensor:
    """[B, N, 2] velocity between the current position and the latest earlier observed one.

    Agents with a single observed step get zero velocity.
    """
    h = batch.hist_len
    steps = torch.arange(h - 1, device=batch.device)
    earlier = batch.hist_mask[:, :, :-1]
    # index of the latest observed step before the current one (-1 if none)
    latest = torch.where(earlier, steps, torch.full_like(steps, -1)).amax(dim=-1)
    has_earlier = latest >= 0
    idx = latest.clamp(min=0)
    prev = torch.gather(batch.hist, 2, idx[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    gap = ((h - 1 - idx).to(batch.hist.dtype) * batch.dt).unsqueeze(-1)
    vel = (batch.current - prev) / gap
    return torch.where(has_earlier.unsqueeze(-1), vel, torch.zeros_like(vel))


class ConstantVelocity(Predictor):
    """K identical samples: the current position moved on at the last observed velocity."""

    def __init__(self, fut_len: int = 12, num_samples: int = 5) -> None:
        super().__init__()
        self.fut_len = fut_len
        self.default_num_samples = num_samples

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        k = num_samples or self.default_num_samples
        vel = last_velocity(batch)  # [B, N, 2]
        t = torch.arange(1, self.fut_len + 1, device=batch.device, dtype=vel.dtype) * batch.dt
        traj = batch.current[:, :, None] + vel[:, :, None] * t[:, None]  # [B, N, T, 2]
        samples = traj[:, :, None].expand(-1, -1, k, -1, -1)
        probs = torch.full(samples.shape[:3], 1.0 / k, device=batch.device, dtype=vel.dtype)
        return Prediction(samples=samples, probs=probs)
