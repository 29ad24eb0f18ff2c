"""Prediction metrics as one torchmetrics Metric, agent-weighted over `pred_mask`, DDP-safe.

Names (contract; K = number of samples):
- `minADE_K` / `minFDE_K`: best of K, mean over scored agents (metres); ADE and FDE minimised separately.
- `MR_K`: nuScenes devkit miss rate: share of agents whose best-of-K trajectory (by max point error) has
  max point error > 2 m.
- `MR_steps_K`: the AdvDO authors' variant: per agent, the share of future steps with error > 2 m,
  minimised over samples, averaged over agents.
- `ORR_K`: nuScenes devkit off-road rate: share of predicted trajectories (all K per agent) with any point
  off the drivable area, averaged per agent then over agents.
- `ORR_steps_K`: share of predicted points off the drivable area, averaged over samples and agents.
Off-road metrics exist only for data with maps: without maps their keys are absent, never 0.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from data.batch import SceneBatch

MISS_THRESHOLD_M = 2.0


def _over_draws(fn, samples: Tensor, batch: SceneBatch) -> dict[str, Tensor]:
    """fn's per-agent values averaged over the draws of samples [B, N, D, K, T, 2]."""
    draws = [fn(samples[:, :, d], batch) for d in range(samples.shape[2])]
    return {key: torch.stack([v[key] for v in draws]).mean(0) for key in draws[0]}


def per_agent_errors(samples: Tensor, batch: SceneBatch) -> dict[str, Tensor]:
    """Per-agent [B, N] best-of-K errors from samples [B, N, K, T, 2] (masked future steps ignored), or
    from D independent draws of K samples [B, N, D, K, T, 2]: the best-of-K errors averaged over the
    draws (a lower-variance estimate of the same expected metric, `eval.score_draws`)."""
    if samples.dim() == 6:
        return _over_draws(per_agent_errors, samples, batch)
    err = torch.linalg.vector_norm(samples - batch.fut[:, :, None], dim=-1)  # [B, N, K, T]
    step = batch.fut_mask[:, :, None].to(err.dtype)  # [B, N, 1, T]
    steps = step.sum(-1).clamp(min=1)
    last = (batch.fut_mask.long().cumsum(-1).argmax(-1))[:, :, None, None]  # last valid future step
    ade = (err * step).sum(-1) / steps  # [B, N, K]
    fde = torch.gather(err, 3, last.expand(*err.shape[:3], 1)).squeeze(-1)
    max_err = (err * step).amax(-1)
    miss_steps = ((err > MISS_THRESHOLD_M).to(err.dtype) * step).sum(-1) / steps
    return {
        "minADE": ade.amin(-1),
        "minFDE": fde.amin(-1),
        "MR": (max_err.amin(-1) > MISS_THRESHOLD_M).to(err.dtype),
        "MR_steps": miss_steps.amin(-1),
    }


def per_agent_offroad(samples: Tensor, batch: SceneBatch) -> dict[str, Tensor]:
    """Per-agent [B, N] off-road rates of samples [B, N, K, T, 2] (or [B, N, D, K, T, 2]: averaged over
    the D draws); needs batch.maps."""
    if samples.dim() == 6:
        return _over_draws(per_agent_offroad, samples, batch)
    off = ~batch.maps.is_drivable(samples)  # [B, N, K, T]
    return {"ORR": off.any(-1).float().mean(-1), "ORR_steps": off.float().mean((-1, -2))}


class TrajectoryMetrics(Metric):
    """Sums of per-agent errors over scored agents; `compute()` returns the named means."""

    full_state_update = False
    higher_is_better = False

    def __init__(self, num_samples: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_samples = num_samples
        for name in ("minADE", "minFDE", "MR", "MR_steps", "ORR", "ORR_steps"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("agents", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("map_agents", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, samples: Tensor, batch: SceneBatch, mask: Tensor | None = None) -> None:
        """samples [B, N, K, T, 2] (or D draws, [B, N, D, K, T, 2]); `mask` [B, N] restricts the scored
        agents further (e.g. Motion only)."""
        if samples.shape[-3] != self.num_samples:
            raise ValueError(f"metrics expect K={self.num_samples} samples, got {samples.shape[-3]}")
        scored = batch.pred_mask if mask is None else batch.pred_mask & mask
        weight = scored.to(torch.float64)
        samples = samples.detach()
        for name, value in per_agent_errors(samples, batch).items():
            setattr(self, name, getattr(self, name) + (value.to(torch.float64) * weight).sum())
        self.agents += weight.sum()
        if batch.maps is not None:
            for name, value in per_agent_offroad(samples, batch).items():
                setattr(self, name, getattr(self, name) + (value.to(torch.float64) * weight).sum())
            self.map_agents += weight.sum()

    def compute(self) -> dict[str, Tensor]:
        k = self.num_samples
        out = {}
        if self.agents > 0:
            for name in ("minADE", "minFDE", "MR", "MR_steps"):
                out[f"{name}_{k}"] = (getattr(self, name) / self.agents).float()
        if self.map_agents > 0:
            for name in ("ORR", "ORR_steps"):
                out[f"{name}_{k}"] = (getattr(self, name) / self.map_agents).float()
        return out


class PlanningAwareMetrics(Metric):
    """Planning-informed metrics (Ivanovic & Pavone, IV 2022): per-agent errors weighted by each agent's
    sensitivity S_i (`planning.cost.sensitivities`), normalised by the sum of the weights:

        PI-ADE_K = sum_i S_i minADE_i / sum_i S_i   (likewise PI-FDE_K, PI-MR_K, PI-ORR_K)

    over the agents given weights (the non-ego scored agents of scenes with an ego). An agent that cannot
    affect the ego's cost (S_i = 0) does not count; the units are those of the plain metric. The weights
    are the caller's: `trainers.robustness` gives the sensitivities to the ground-truth futures
    (`planning.cost.agent_weights`), the same in every row. Also `PI_sensitivity_K`: the mean S_i over
    those agents, `PI_effective_agents_K`: (sum_i S_i)^2 / sum_i S_i^2 (Kish's effective number of
    agents the weighted means rest on), and `PI_agents`. DDP-safe (summed states).
    """

    full_state_update = False
    higher_is_better = False

    def __init__(self, num_samples: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.num_samples = num_samples
        for name in ("ADE", "FDE", "MR", "ORR", "weight", "weight_sq", "map_weight", "agents"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, samples: Tensor, batch: SceneBatch, weight: Tensor, agents: Tensor) -> None:
        """samples [B, N, K, T, 2] (or D draws, [B, N, D, K, T, 2]); weight [B, N] sensitivities (>= 0);
        agents [B, N] bool, the agents that enter (their weight may be 0)."""
        w = torch.where(agents, weight, torch.zeros_like(weight)).detach().to(torch.float64)
        errors = per_agent_errors(samples.detach(), batch)
        for name, key in (("ADE", "minADE"), ("FDE", "minFDE"), ("MR", "MR")):
            setattr(self, name, getattr(self, name) + (errors[key].to(torch.float64) * w).sum())
        self.weight += w.sum()
        self.weight_sq += (w**2).sum()
        self.agents += agents.sum()
        if batch.maps is not None:
            off = per_agent_offroad(samples.detach(), batch)["ORR"].to(torch.float64)
            self.ORR += (off * w).sum()
            self.map_weight += w.sum()

    def compute(self) -> dict[str, Tensor]:
        k = self.num_samples
        out = {"PI_agents": self.agents.float()}
        if self.agents > 0:
            out[f"PI_sensitivity_{k}"] = (self.weight / self.agents).float()
        if self.weight > 0:
            out[f"PI_effective_agents_{k}"] = (self.weight**2 / self.weight_sq).float()
            for name in ("ADE", "FDE", "MR"):
                out[f"PI-{name}_{k}"] = (getattr(self, name) / self.weight).float()
        if self.map_weight > 0:
            out[f"PI-ORR_{k}"] = (self.ORR / self.map_weight).float()
        return out
