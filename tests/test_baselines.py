"""Constant-velocity and LSTM baselines: definitions, sampling, differentiability w.r.t. the history."""

import torch

from models.constant_velocity import ConstantVelocity
from models.lstm import LSTMPredictor
from tests.factories import make_batch


def test_constant_velocity_extrapolates_the_last_observed_displacement():
    batch = make_batch(batch_size=2, num_agents=3, hist_len=4, fut_len=6)
    # agent 0 of scene 0: step -1 missing, so the velocity spans steps -2 -> 0 (two intervals)
    hist_mask = batch.hist_mask.clone()
    hist_mask[0, 0, 2] = False
    batch = batch.replace(hist_mask=hist_mask)
    pred = ConstantVelocity(fut_len=6, num_samples=3)(batch)
    assert pred.samples.shape == (2, 3, 3, 6, 2)
    assert torch.equal(pred.samples[:, :, 0], pred.samples[:, :, 2])
    h = batch.hist
    v = (h[0, 0, 3] - h[0, 0, 1]) / (2 * batch.dt)
    expected = h[0, 0, 3] + v * batch.dt * torch.arange(1, 7).float()[:, None]
    assert torch.allclose(pred.samples[0, 0, 0], expected, atol=1e-5)
    v1 = (h[1, 1, 3] - h[1, 1, 2]) / batch.dt
    assert torch.allclose(pred.samples[1, 1, 0, 0], h[1, 1, 3] + v1 * batch.dt, atol=1e-5)


def test_constant_velocity_single_observation_stands_still():
    batch = make_batch(batch_size=1, num_agents=2)
    mask = batch.hist_mask.clone()
    mask[0, 1, :3] = False
    pred = ConstantVelocity()(batch.replace(hist_mask=mask))
    assert torch.allclose(pred.samples[0, 1], batch.hist[0, 1, -1].expand_as(pred.samples[0, 1]))


def test_lstm_samples_differ_and_gradients_reach_history_and_heading():
    torch.manual_seed(0)
    model = LSTMPredictor(hidden=16, latent=4).eval()
    batch = make_batch(batch_size=2, num_agents=3)
    hist = batch.hist.clone().requires_grad_(True)
    heading = batch.heading.clone().requires_grad_(True)
    pred = model(batch.replace(hist=hist, heading=heading), num_samples=4)
    assert pred.samples.shape == (2, 3, 4, 12, 2)
    assert (pred.samples[:, :, 0] - pred.samples[:, :, 1]).abs().amax() > 1e-4
    pred.samples.sum().backward()
    assert hist.grad.abs().sum() > 0 and heading.grad.abs().sum() > 0
    assert torch.isfinite(hist.grad).all()


def test_lstm_loss_ignores_padding_and_decreases():
    torch.manual_seed(0)
    model = LSTMPredictor(hidden=16, latent=4)
    batch = make_batch(batch_size=3, num_agents=4)
    garbage = batch.hist.clone()
    garbage[~batch.agent_mask] = 1e4
    torch.manual_seed(1)
    a = model.loss(batch)["mse"]
    torch.manual_seed(1)
    b = model.loss(batch.replace(hist=garbage))["mse"]
    assert torch.allclose(a, b)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(30):
        optimizer.zero_grad()
        loss = model.loss(batch)["loss"]
        loss.backward()
        optimizer.step()
        first = first if first is not None else loss.item()
    assert loss.item() < 0.5 * first
