"""The ego rule, the planning cost's sensitivities (hand-computed), PI metrics and ΔSensitivity."""

import math

import pytest
import torch

from data.batch import PEDESTRIAN
from planning.cost import aggregated_sensitivity, nearby_agents, predictive_collision, sensitivities
from planning.ego import ego_candidates, select_ego
from tests.factories import make_batch
from trainers.metrics import PlanningAwareMetrics


def placed(batch, positions):
    """Put agent i's whole track at a constant offset so that its current position is positions[i]."""
    cur = batch.current
    shift = torch.tensor(positions, dtype=batch.hist.dtype)[None] - cur[:, : len(positions)]
    hist, fut = batch.hist.clone(), batch.fut.clone()
    hist[:, : len(positions)] += shift[:, :, None]
    fut[:, : len(positions)] += shift[:, :, None]
    return batch.replace(hist=hist, fut=fut)


def test_ego_is_the_nearest_candidate_other_than_the_adversary():
    batch = placed(
        make_batch(1, 5, with_maps=False, seed=1, agents_per_scene=[5]),
        [[0, 0], [30, 0], [5, 0], [8, 0], [50, 0]],
    )
    adv = torch.tensor([0])
    assert select_ego(batch, adv).tolist() == [2]  # agent 2 is 5 m away
    fut_mask = batch.fut_mask.clone()
    fut_mask[0, 2, -1] = False  # not observed at every future step: no plan, not an ego
    assert select_ego(batch.replace(fut_mask=fut_mask), adv).tolist() == [3]
    types = batch.agent_type.clone()
    types[0, 2] = PEDESTRIAN
    assert select_ego(batch.replace(agent_type=types), adv).tolist() == [3]
    assert select_ego(batch, torch.tensor([2])).tolist() == [3]  # never the adversary itself


def test_scene_without_a_candidate_has_no_ego():
    batch = make_batch(2, 3, with_maps=False, seed=2, agents_per_scene=[3, 3])
    hist = batch.hist.clone()
    hist[1] = hist[1, :, -1:].expand_as(hist[1])  # scene 1: nobody moves
    batch = batch.replace(hist=hist)
    assert not ego_candidates(batch)[1].any()
    assert select_ego(batch, torch.tensor([0, 0]))[1] == -1


# --- the planning cost and its sensitivities (hand-computed values) -------------------------------------


THETA6 = 0.241  # their learned predictive-collision weight, horizon 6 (motion-plan ego)
THETA4 = 1.440


def static_agents(points, k=3, t=12):
    """Samples [1, N, K, T, 2] of agents standing still at `points` (all K samples equal)."""
    p = torch.tensor(points, dtype=torch.float32)
    return p[None, :, None, None, :].expand(1, len(points), k, t, 2).clone()


def straight_plan(t=12):
    """The ego drives along the x axis at 1 m per step: (0, 0), (1, 0), ..."""
    return torch.stack([torch.arange(t, dtype=torch.float32), torch.zeros(t)], -1)[None]


def test_sensitivity_matches_the_closed_form():
    # agent 0 stands 2 m beside the plan's step 2 (its unique closest approach): dbar = 2, so
    # S = theta * (dbar / 2) * exp(-dbar^2 / 4) = 0.241 * exp(-1) = 0.088659
    samples = static_agents([[2.0, 2.0], [2.0, 60.0]])
    agents = torch.ones(1, 2, dtype=torch.bool)
    s = sensitivities(straight_plan(), samples, agents)
    assert s[0, 0].item() == pytest.approx(THETA6 * math.exp(-1.0), rel=1e-5)
    assert s[0, 1].item() == 0.0  # 60 m away: its prediction cannot affect the ego's cost
    assert predictive_collision(straight_plan(), samples)[0, 0].item() == pytest.approx(
        THETA6 * math.exp(-1.0)
    )


def test_moving_a_prediction_into_the_ego_path_raises_its_weight():
    plan, agents = straight_plan(), torch.ones(1, 3, dtype=torch.bool)
    s = sensitivities(plan, static_agents([[2.0, 12.0], [2.0, 4.0], [2.0, 1.5]]), agents)[0]
    assert s[0] < s[1] < s[2]
    # closed form at 4 m: 0.241 * 2 * exp(-4)
    assert s[1].item() == pytest.approx(THETA6 * 2 * math.exp(-4.0), rel=1e-5)
    outside = sensitivities(plan, static_agents([[2.0, 1.5]]), torch.zeros(1, 1, dtype=torch.bool))
    assert outside.item() == 0.0  # agents that do not enter get no weight


def test_pi_metrics_weight_errors_by_sensitivity():
    batch = make_batch(1, 3, with_maps=False, seed=3, agents_per_scene=[3])
    samples = batch.fut[:, :, None].expand(-1, -1, 5, -1, -1).clone()
    samples[0, 0] += torch.tensor([1.0, 0.0])  # ADE 1 m
    samples[0, 1] += torch.tensor([0.0, 3.0])  # ADE 3 m
    samples[0, 2] += torch.tensor([0.0, 9.0])  # ADE 9 m, but weight 0
    metric = PlanningAwareMetrics(5)
    metric.update(samples, batch, torch.tensor([[1.0, 3.0, 0.0]]), torch.ones(1, 3, dtype=torch.bool))
    out = metric.compute()
    assert out["PI-ADE_5"].item() == pytest.approx((1 * 1 + 3 * 3) / 4)
    assert out["PI-MR_5"].item() == pytest.approx(3 / 4)  # only agent 1 (3 m) misses by > 2 m
    assert out["PI_sensitivity_5"].item() == pytest.approx(4 / 3) and out["PI_agents"].item() == 3


def test_aggregated_sensitivity_of_the_adversary():
    # the other agent passes (0, 0) at step 1; the adversary stands at (0, 2): dbar = 2 over H = 4 steps,
    # S = 1.44 * (2 / 2) * exp(-1) = 0.52974
    others = torch.tensor([[[[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], [[0.0, 30.0]] * 4]])
    adv = torch.tensor([[[0.0, 2.0]] * 4])
    nearby = nearby_agents(adv, others, torch.ones(1, 2, dtype=torch.bool))
    assert nearby.tolist() == [[True, False]]  # within 5 m / 28 m away
    sigma = aggregated_sensitivity(adv, others, nearby)
    assert sigma.item() == pytest.approx(THETA4 * math.exp(-1.0), rel=1e-5)
    closer = aggregated_sensitivity(adv - torch.tensor([0.0, 0.6]), others, nearby)
    assert closer.item() > sigma.item()  # ΔSensitivity of moving the adversary 0.6 m closer is positive


# --- the wiring in trainers.robustness: ground-truth weights shared by every row, ΔSensitivity ----------


def side_by_side(hist_len=4, fut_len=12, dt=0.5):
    """One scene of four vehicles driving along x: the ego (0) at y = 0 at 5 m/s; agent 1 10 m ahead at
    y = 2, 5 m/s (time-aligned gap ~10 m: weight ~0); agent 2 1 m behind at y = 2, 6 m/s, beside the ego
    1 s from now (smallest gap 2 m, at one future step: the largest weight); agent 3 3 m ahead at
    y = -2.5, 4.5 m/s (smallest gap hypot(1.5, 2.5) at the 6th future step). Current frame: hist_len - 1."""
    from data.batch import VEHICLE, SceneBatch

    t = (torch.arange(hist_len + fut_len, dtype=torch.float32) - (hist_len - 1)) * dt
    starts = [(0.0, 0.0, 5.0), (10.0, 2.0, 5.0), (-1.0, 2.0, 6.0), (3.0, -2.5, 4.5)]
    tracks = torch.stack([torch.stack([x + v * t, torch.full_like(t, y)], -1) for x, y, v in starts])[None]
    n = len(starts)
    ones = torch.ones(1, n, dtype=torch.bool)
    return SceneBatch(
        hist=tracks[:, :, :hist_len].contiguous(),
        hist_mask=ones[..., None].expand(1, n, hist_len).clone(),
        fut=tracks[:, :, hist_len:].contiguous(),
        fut_mask=ones[..., None].expand(1, n, fut_len).clone(),
        agent_mask=ones,
        pred_mask=ones.clone(),
        heading=torch.zeros(1, n, hist_len),
        agent_type=torch.full((1, n), VEHICLE),
        origin=torch.zeros(1, 2),
        dt=dt,
        maps=None,
        scene_name=["side-by-side"],
        frame=torch.zeros(1, dtype=torch.long),
    )


class SwerveAway:
    """A scripted attack on agent 2: its last history point moved 3 m away from the ego (y + 3), so a
    constant-velocity prediction of it leaves the ego's path (an attack that lowers the prediction's
    sensitivity, not the agent's)."""

    num_frames = 1

    def __call__(self, predictor, batch):
        from advdo.scenes import AttackResult

        hist = batch.hist.clone()
        hist[:, 2, -1, 1] += 3.0
        b = batch.batch_size
        return AttackResult(
            batch=batch.replace(hist=hist),
            adv_index=torch.full((b,), 2),
            attacked=torch.ones(b, dtype=torch.bool),
            scene_index=torch.arange(b),
        )


def test_pi_weights_are_the_ground_truth_sensitivities_in_every_row():
    from models.constant_velocity import ConstantVelocity
    from planning.cost import agent_weights
    from trainers.metrics import per_agent_errors
    from trainers.robustness import evaluate_attacks

    batch = side_by_side()
    model = ConstantVelocity()
    out = evaluate_attacks(model, [batch], {"swerve": SwerveAway()}, 5, progress=False)["swerve"]
    adv_batch = SwerveAway()(model, batch).batch
    enter = torch.tensor([[False, True, True, True]])  # every scored agent but the ego (agent 0)
    weight = agent_weights(batch.fut[:, 0], batch.fut, batch.fut_mask, enter)[0]
    # hand values: S = theta (dbar / 2) exp(-dbar^2 / 4) with the time-aligned gaps of the futures
    assert weight[2].item() == pytest.approx(THETA6 * math.exp(-1.0), rel=1e-4)
    gap3 = math.hypot(1.5, 2.5)
    assert weight[3].item() == pytest.approx(THETA6 * gap3 / 2 * math.exp(-(gap3**2) / 4), rel=1e-4)
    assert weight[1].item() < 1e-9
    for prefix, inputs in (("", adv_batch), ("benign/", batch)):
        ade = per_agent_errors(model(inputs, num_samples=5).samples, batch)["minADE"][0]
        expected = float((weight * ade).sum() / weight.sum())
        assert out[f"{prefix}PI-ADE_5"] == pytest.approx(expected, rel=1e-5), prefix
    assert out["PI_sensitivity_5"] == pytest.approx(out["benign/PI_sensitivity_5"])  # the same weights
    effective = float(weight.sum() ** 2 / (weight**2).sum())
    assert out["PI_effective_agents_5"] == pytest.approx(effective, rel=1e-5)
    # the option of their analysis.py: 1 + c S
    plus = evaluate_attacks(model, [batch], {"swerve": SwerveAway()}, 5, progress=False, pi_offset=10.0)
    w10 = torch.tensor([0.0, 1.0, 1.0, 1.0]) + 10 * weight
    ade = per_agent_errors(model(adv_batch, num_samples=5).samples, batch)["minADE"][0]
    assert plus["swerve"]["PI-ADE_5"] == pytest.approx(float((w10 * ade).sum() / w10.sum()), rel=1e-5)


def test_delta_sensitivity_is_the_adversary_s_change_over_the_nearby_agents():
    from models.constant_velocity import ConstantVelocity
    from trainers.robustness import evaluate_attacks

    batch = side_by_side()
    out = evaluate_attacks(ConstantVelocity(), [batch], {"swerve": SwerveAway()}, 5, progress=False)["swerve"]
    adv = SwerveAway()(None, batch).batch.hist[:, 2]
    others = batch.hist
    valid = torch.tensor([[True, True, False, True]])  # everyone but the adversary
    nearby = nearby_agents(batch.hist[:, 2], others, valid)
    assert nearby.tolist() == [[True, False, False, False]]  # agents 1 and 3: never within 5 m
    orig = batch.hist[:, 2]
    expected = aggregated_sensitivity(adv, others, nearby) - aggregated_sensitivity(orig, others, nearby)
    assert out["delta_sensitivity"] == pytest.approx(float(expected[0]), rel=1e-5)
    assert out["delta_sensitivity_abs"] == pytest.approx(abs(float(expected[0])), rel=1e-5)
    assert out["delta_sensitivity_scenes"] == 1 and out["delta_sensitivity_agents"] == 1
    assert float(expected[0]) != 0.0
