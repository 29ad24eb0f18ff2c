"""The ego's planning cost term that predictions enter, and the sensitivities derived from it.

After Ivanovic & Pavone, "Injecting Planning-Awareness into Prediction and Detection Evaluation" (IV
2022), as their public code (BorisIvanovic/PlanningAwareEvaluation, `nuScenes_env.py`) computes it. Their
nuScenes planning cost is a learned (continuous inverse optimal control) weighted sum of six features:
lane offset, heading error, goal distance, proximity to the nearest agent's *current* position, control
effort, and the *predictive collision* term. Only the last one depends on the other agents' predicted
futures, so it alone makes the derivative of the cost with respect to a prediction:

    J_i = theta_pc * exp(-dbar_i^2 / 4),   dbar_i = sum_k pi_k * min_{t <= ph} ||ego_t - y_{i,k,t}||

for agent i with predicted samples y_{i,k} of weights pi_k (here K equally weighted samples, pi_k = 1/K)
and the ego's plan ego_t (its ground-truth future, `planning.ego`). Agent i's **sensitivity** is

    S_i = sum_k max_t ||dJ_i / dy_{i,k,t}||_2

(L2 over x, y; the max over time; summed over samples), taken with `torch.autograd` for every agent of
a batch in one call: the J_i are separable, so the gradient of sum_i J_i w.r.t. y_i is dJ_i / dy_i.
Closed form: S_i = theta_pc * (dbar_i / 2) * exp(-dbar_i^2 / 4), 0 for an agent on the ego's path and
far away, largest at dbar = sqrt(2) m. theta_pc is their learned weight for the prediction horizon ph:
`PREDICTIVE_COLLISION_WEIGHT` (motion-plan ego, their `nuScenes_data.py`).
"""

from __future__ import annotations

import torch
from torch import Tensor

# their learned weights of the predictive-collision term per prediction horizon (steps of 0.5 s)
PREDICTIVE_COLLISION_WEIGHT = {2: 1.681, 4: 1.440, 6: 0.241}
DEFAULT_HORIZON = 6  # 3 s at nuScenes' 0.5 s
RBF_SCALE = 4.0  # exp(-d^2 / 4)


def check_horizon(horizon: int) -> float:
    if horizon not in PREDICTIVE_COLLISION_WEIGHT:
        raise ValueError(
            f"planning horizon must be one of {sorted(PREDICTIVE_COLLISION_WEIGHT)} (steps with learned "
            f"weights), got {horizon}"
        )
    return PREDICTIVE_COLLISION_WEIGHT[horizon]


def predictive_collision(plan: Tensor, samples: Tensor, horizon: int = DEFAULT_HORIZON) -> Tensor:
    """J_i [B, N] of the ego plan [B, T, 2] against samples [B, N, K, T, 2] (module docstring)."""
    theta = check_horizon(horizon)
    gap = (samples[..., :horizon, :] - plan[:, None, None, :horizon]).norm(dim=-1)  # [B, N, K, ph]
    dbar = gap.amin(-1).mean(-1)  # pi_k = 1 / K
    return theta * torch.exp(-(dbar**2) / RBF_SCALE)


def sensitivities(plan: Tensor, samples: Tensor, agents: Tensor, horizon: int = DEFAULT_HORIZON) -> Tensor:
    """S_i [B, N] of the ego's cost to each agent's predicted samples [B, N, K, T, 2], 0 outside `agents`
    [B, N] bool (e.g. the scored agents other than the ego, in scenes with an ego)."""
    with torch.enable_grad():
        y = samples.detach().requires_grad_(True)
        cost = predictive_collision(plan.detach(), y, horizon)
        (grad,) = torch.autograd.grad(torch.where(agents, cost, torch.zeros_like(cost)).sum(), y)
    sens = grad.norm(dim=-1).amax(-1).sum(-1)  # L2 over x, y; max over time; sum over samples
    return torch.where(agents, sens, torch.zeros_like(sens))


def agent_weights(
    plan: Tensor,
    future: Tensor,
    future_mask: Tensor,
    agents: Tensor,
    horizon: int = DEFAULT_HORIZON,
    offset: float | None = None,
) -> Tensor:
    """The PI metrics' per-agent weights [B, N]: the sensitivity of the ego's cost to each agent's
    **ground-truth future** (future [B, N, T, 2], observed at future_mask [B, N, T]) as the one "prediction"
    (K = 1), as their `analysis.py` records it (`gt_future_sensitivities`). They depend on the scene only,
    never on the predictions being scored, so every row of an evaluation (benign and every attack) weighs
    the same agent alike. Unobserved future steps are moved far away (they never give the minimum gap).
    `offset` = c gives their commented-out variant 1 + c S_i (every agent counts at least 1); None: S_i.
    """
    far = torch.full_like(future, 1e6)
    gt = torch.where(future_mask[..., None], future, far)[:, :, None]  # [B, N, 1, T, 2]
    sens = sensitivities(plan, gt, agents, horizon)
    if offset is not None:
        sens = torch.where(agents, 1.0 + offset * sens, torch.zeros_like(sens))
    return sens


NEARBY_RADIUS = 5.0  # rho of the AdvDO appendix, m


def aggregated_sensitivity(
    adv_hist: Tensor, others: Tensor, nearby: Tensor, horizon: int | None = None
) -> Tensor:
    """The AdvDO appendix's SigmaSensitivity(X_adv, X) [M]: the mean over the m nearby agents i of the
    sensitivity of agent i's cost, with its own history X_i as its plan, to the adversary's history.

    adv_hist [M, H, 2]; others [M, N, H, 2] (the other agents' histories); nearby [M, N] bool (the m agents
    that enter; rows with none give 0). The cost is `predictive_collision` with the adversary as the one
    "prediction" (K = 1) over the H history steps (horizon H, which must have a learned weight).
    """
    m, n, h, _ = others.shape
    horizon = h if horizon is None else horizon
    with torch.enable_grad():
        x = adv_hist.detach()[:, None].expand(m, n, h, 2).reshape(m * n, 1, 1, h, 2).requires_grad_(True)
        cost = predictive_collision(others.detach().reshape(m * n, h, 2), x, horizon).view(m, n)
        (grad,) = torch.autograd.grad(torch.where(nearby, cost, torch.zeros_like(cost)).sum(), x)
    sens = grad.view(m, n, h, 2).norm(dim=-1).amax(-1)  # [M, N]
    count = nearby.sum(-1)
    return torch.where(nearby, sens, torch.zeros_like(sens)).sum(-1) / count.clamp(min=1)


def nearby_agents(adv_hist: Tensor, others: Tensor, valid: Tensor, radius: float = NEARBY_RADIUS) -> Tensor:
    """[M, N] bool: agents (`valid` [M, N]) whose history comes within `radius` of the adversary's at some
    common step (adv_hist [M, H, 2], others [M, N, H, 2])."""
    gap = (others - adv_hist[:, None]).norm(dim=-1).amin(-1)  # [M, N]
    return valid & (gap < radius)
