"""Predictor interface (contract): `forward(batch, num_samples) -> Prediction`, `loss(batch) -> dict`."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from data.batch import SceneBatch


@dataclass(frozen=True)
class Prediction:
    samples: Tensor  # [B, N, K, T, 2], same frame and units as batch.fut
    probs: Tensor | None = None  # [B, N, K], sums to 1 over K where given


class Predictor(nn.Module, abc.ABC):
    """A trajectory predictor over SceneBatches.

    Implementations compute every feature they need (velocities, headings, map patches) from the batch
    inside `forward`, so gradients with respect to `batch.hist` and `batch.heading` see a consistently
    perturbed history. `default_num_samples` is the K that metrics use unless told otherwise.
    """

    default_num_samples: int = 5

    @abc.abstractmethod
    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction: ...

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        """Training losses; the 'loss' entry is optimised. Parameter-free predictors cannot be trained."""
        raise NotImplementedError(
            f"{type(self).__name__} has no training loss (it has no parameters); run it with train=false"
        )

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())


def agent_frame(batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor]:
    """Current position [B, N, 2] and heading rotation (cos, sin) [B, N] of every agent."""
    heading = batch.heading[:, :, -1]
    return batch.current, torch.cos(heading), torch.sin(heading)


def to_agent_frame(points: Tensor, center: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Scene-frame points [B, N, ..., 2] -> agent frame (x forward, y left)."""
    extra = points.dim() - center.dim()
    shape = center.shape[:2] + (1,) * extra
    c, s = cos.view(shape), sin.view(shape)
    d = points - center.view(*center.shape[:2], *((1,) * extra), 2)
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def from_agent_frame(points: Tensor, center: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Inverse of `to_agent_frame`."""
    extra = points.dim() - center.dim()
    shape = center.shape[:2] + (1,) * extra
    c, s = cos.view(shape), sin.view(shape)
    x, y = points[..., 0], points[..., 1]
    rotated = torch.stack([c * x - s * y, s * x + c * y], dim=-1)
    return rotated + center.view(*center.shape[:2], *((1,) * extra), 2)


def observed_velocity(batch: SceneBatch) -> Tensor:
    """Per-step velocities [B, N, H, 2] from observed positions (0 where a step or its predecessor is
    missing).

    Computed from `batch.hist` so that perturbing the history changes it consistently.
    """
    diff = (batch.hist[:, :, 1:] - batch.hist[:, :, :-1]) / batch.dt
    valid = (batch.hist_mask[:, :, 1:] & batch.hist_mask[:, :, :-1]).unsqueeze(-1)
    vel = torch.where(valid, diff, torch.zeros_like(diff))
    return torch.cat([torch.zeros_like(vel[:, :, :1]), vel], dim=2)
