"""TrajectoryMetrics against values computed by hand for tiny scenes, padding and masks included."""

import pytest
import torch

from data.batch import RasterMap
from tests.factories import make_batch
from trainers.metrics import TrajectoryMetrics


def _batch_with_future(fut: torch.Tensor, pred_mask: torch.Tensor, agent_mask: torch.Tensor, maps=None):
    b, n, t, _ = fut.shape
    base = make_batch(
        batch_size=b, num_agents=n, hist_len=2, fut_len=t, with_maps=False, agents_per_scene=[n] * b
    )
    return base.replace(
        fut=fut,
        fut_mask=torch.ones(b, n, t, dtype=torch.bool),
        agent_mask=agent_mask,
        pred_mask=pred_mask,
        maps=maps,
    )


def test_ade_fde_mr_by_hand_with_padding_and_unscored_agents():
    # one scene, 3 agents: agent 0 scored, agent 1 not scored, agent 2 padding; T = 2, K = 2
    fut = torch.zeros(1, 3, 2, 2)
    samples = torch.zeros(1, 3, 2, 2, 2)
    # agent 0, sample 0: errors (1, 3) -> ADE 2, FDE 3, max 3; sample 1: errors (2.5, 0.5) -> ADE 1.5, FDE 0.5
    samples[0, 0, 0, :, 0] = torch.tensor([1.0, 3.0])
    samples[0, 0, 1, :, 0] = torch.tensor([2.5, 0.5])
    samples[0, 1] = 100.0  # unscored agent: huge error must not count
    samples[0, 2] = 1e6  # padding agent
    batch = _batch_with_future(
        fut, pred_mask=torch.tensor([[True, False, False]]), agent_mask=torch.tensor([[True, True, False]])
    )
    metric = TrajectoryMetrics(num_samples=2)
    metric.update(samples, batch)
    out = metric.compute()
    assert out["minADE_2"].item() == pytest.approx(1.5)
    assert out["minFDE_2"].item() == pytest.approx(0.5)
    # devkit MR: best-of-K by max error = min(3, 2.5) = 2.5 > 2 -> missed
    assert out["MR_2"].item() == pytest.approx(1.0)
    # steps variant: sample 0 misses 1/2 steps (3 > 2), sample 1 misses 1/2 (2.5 > 2) -> min 0.5
    assert out["MR_steps_2"].item() == pytest.approx(0.5)
    assert "ORR_2" not in out and "ORR_steps_2" not in out


def test_agent_weighted_accumulation_over_batches():
    metric = TrajectoryMetrics(num_samples=1)
    for errors in ([1.0], [2.0, 4.0]):
        n = len(errors)
        fut = torch.zeros(1, n, 1, 2)
        samples = torch.zeros(1, n, 1, 1, 2)
        samples[0, :, 0, 0, 1] = torch.tensor(errors)
        mask = torch.ones(1, n, dtype=torch.bool)
        metric.update(samples, _batch_with_future(fut, mask, mask))
    # agent-weighted mean of 1, 2, 4 (not the mean of batch means 1 and 3)
    assert metric.compute()["minADE_1"].item() == pytest.approx(7.0 / 3)


def test_off_road_rates_by_hand():
    image = torch.zeros(1, 3, 30, 30, dtype=torch.uint8)
    image[0, 0, :, :15] = 255  # drivable for y < 5 m
    maps = RasterMap(image=image, corner=torch.zeros(1, 2), size=torch.tensor([[30, 30]]), scale=3.0)
    fut = torch.full((1, 1, 2, 2), 1.0)
    samples = torch.full((1, 1, 2, 2, 2), 1.0)
    samples[0, 0, 1, 1] = torch.tensor([1.0, 8.0])  # sample 1: second point off-road
    mask = torch.ones(1, 1, dtype=torch.bool)
    metric = TrajectoryMetrics(num_samples=2)
    metric.update(samples, _batch_with_future(fut, mask, mask, maps=maps))
    out = metric.compute()
    assert out["ORR_2"].item() == pytest.approx(0.5)  # 1 of 2 trajectories leaves the road
    assert out["ORR_steps_2"].item() == pytest.approx(0.25)  # 1 of 4 points


def test_extra_mask_restricts_scored_agents_and_k_is_checked():
    fut = torch.zeros(1, 2, 1, 2)
    samples = torch.zeros(1, 2, 1, 1, 2)
    samples[0, 1, 0, 0, 0] = 3.0
    mask = torch.ones(1, 2, dtype=torch.bool)
    metric = TrajectoryMetrics(num_samples=1)
    metric.update(samples, _batch_with_future(fut, mask, mask), mask=torch.tensor([[False, True]]))
    assert metric.compute()["minADE_1"].item() == pytest.approx(3.0)
    with pytest.raises(ValueError, match="K=1"):
        metric.update(torch.zeros(1, 2, 3, 1, 2), _batch_with_future(fut, mask, mask))


def test_offroad_by_speed_bins_agents_by_current_speed_and_averages_per_bin():
    from benchmarks.offroad_by_speed import offroad_by_speed
    from models.constant_velocity import ConstantVelocity

    # a 10 m x 10 m raster, drivable for x < 5 m only (rows run along x at 3 px/m)
    image = torch.zeros(1, 3, 30, 30, dtype=torch.uint8)
    image[0, 0, :15] = 255
    maps = RasterMap(image=image, corner=torch.zeros(1, 2), size=torch.tensor([[30, 30]]), scale=3.0)
    # agent 0 parked at x = 1 (speed 0), agent 1 at x = 2 driving +x at 2 m/s, agent 2 padding
    hist = torch.zeros(1, 3, 2, 2)
    hist[0, 0, :, 0] = 1.0
    hist[0, 1, :, 0] = torch.tensor([1.0, 2.0])
    fut = torch.zeros(1, 3, 4, 2)
    fut[0, 0, :, 0] = 1.0
    fut[0, 1, :, 0] = torch.tensor([2.5, 3.0, 3.5, 4.0])  # brakes: stays on the road
    agent_mask = torch.tensor([[True, True, False]])
    batch = _batch_with_future(fut, agent_mask, agent_mask, maps=maps).replace(
        hist=hist, hist_mask=torch.ones(1, 3, 2, dtype=torch.bool), dt=0.5
    )
    out = offroad_by_speed({"cv": ConstantVelocity(fut_len=4, num_samples=2)}, [batch], 2, [0.0, 0.5])
    slow, moving = out["bins"]
    assert (slow["agents"], moving["agents"], out["all"]["agents"]) == (1, 1, 2)
    assert (slow["speed_max"], moving["speed_max"]) == (0.5, None)
    # constant velocity: the parked car stays on the road; the moving one reaches x = 3, 4, 5, 6
    assert slow["cv/ORR_2"] == 0.0 and moving["cv/ORR_2"] == 1.0
    assert moving["cv/ORR_steps_2"] == pytest.approx(0.5)  # x = 5 and 6 lie off the road
    assert out["all"]["cv/ORR_2"] == pytest.approx(0.5)
    assert out["all"]["ground_truth/ORR_2"] == 0.0
