import math

import torch

from advdo.dynamics import (
    interpolate_missing,
    inverse,
    rollout,
    rollout_backward,
    unwrap,
    upsample,
    wrap_angle,
)


def smooth_controls(shape, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.cumsum(torch.randn(*shape, steps, generator=g) * 0.2, -1).clamp(-3, 2)
    k = torch.cumsum(torch.randn(*shape, steps, generator=g) * 0.005, -1).clamp(-0.15, 0.15)
    return torch.stack([a, k], -1)


def start_states(shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(*shape, 4, generator=g)
    s[..., :2] *= 20
    s[..., 2] = s[..., 2] * 3
    s[..., 3] = 4 + 8 * torch.rand(*shape, generator=g)
    return s


def test_rollout_inverse_round_trip():
    s0 = start_states((3, 5)).double()
    u = smooth_controls((3, 5), 20).double()
    states = rollout(s0, u, 0.1)
    assert states.shape == (3, 5, 21, 4)
    est, controls = inverse(states[..., :2], 0.1)
    # the inverse reproduces heading, speed and all but the last (unobservable) control
    assert wrap_angle(est[..., :-1, 2] - states[..., :-1, 2]).abs().max() < 1e-6
    assert torch.allclose(est[..., :-1, 3], states[..., :-1, 3], atol=1e-6)
    assert torch.allclose(controls[..., :-1, :], u[..., :-1, :], atol=1e-5)
    again = rollout(est[..., 0, :], controls, 0.1)
    assert torch.allclose(again[..., :2], states[..., :2], atol=1e-6)


def test_backward_rollout_inverts_forward():
    s0 = start_states((4,))
    u = smooth_controls((4,), 15)
    fwd = rollout(s0, u, 0.1)
    back = rollout_backward(fwd[:, -1], u, 0.1)
    assert torch.allclose(back, fwd, atol=1e-4)


def test_leading_dims_are_independent():
    s0 = start_states((2, 3))
    u = smooth_controls((2, 3), 10)
    batched = rollout(s0, u, 0.1)
    single = rollout(s0[1, 2], u[1, 2], 0.1)
    assert torch.allclose(batched[1, 2], single)


def test_heading_is_unwrapped_across_pi():
    # a left turn through heading pi: the heading keeps growing instead of jumping by -2 pi
    s0 = torch.tensor([0.0, 0.0, math.pi - 0.3, 10.0])
    u = torch.tensor([0.0, 0.1]).expand(12, 2)
    states = rollout(s0, u, 0.1)
    est, _ = inverse(states[:, :2], 0.1)
    assert bool((torch.diff(est[:-1, 2]) > 0).all())
    assert est[-2, 2] > math.pi
    assert torch.allclose(unwrap(wrap_angle(states[:, 2])), states[:, 2], atol=1e-5)


def test_stationary_holds_heading_and_zero_curvature():
    pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    states, controls = inverse(pos, 0.5)
    assert torch.isfinite(states).all() and torch.isfinite(controls).all()
    assert torch.allclose(states[1:3, 2], torch.zeros(2))  # held through the stop
    assert controls[1, 1] == 0 and controls[2, 1] == 0  # no turning on the spot
    # fully stationary: heading from the fallback
    still, c = inverse(torch.zeros(2, 5, 2), 0.1, heading_fallback=torch.tensor([0.7, -1.0]))
    assert torch.allclose(still[..., 2], torch.tensor([[0.7] * 5, [-1.0] * 5]))
    assert (c == 0).all()


def test_gradients_finite_everywhere():
    g = torch.Generator().manual_seed(1)
    moving = torch.cumsum(torch.randn(3, 8, 2, generator=g), 1)
    stationary = torch.zeros(1, 8, 2)
    repeated = moving[:1].repeat_interleave(2, dim=1)[:, :8]  # every other step stands still
    pos = torch.cat([moving, stationary, repeated]).requires_grad_(True)
    states, controls = inverse(pos, 0.1)
    out = rollout(states[..., 0, :], controls, 0.1)
    (out.sum() + states.sum() + controls.sum()).backward()
    assert torch.isfinite(pos.grad).all()
    u = torch.zeros(2, 10, 2, requires_grad=True)
    s0 = torch.zeros(2, 4, requires_grad=True)  # zero speed, zero controls
    (rollout(s0, u, 0.1).sum() + rollout_backward(s0, u, 0.1).sum()).backward()
    assert torch.isfinite(u.grad).all() and torch.isfinite(s0.grad).all()


def test_interpolate_missing():
    pos = torch.tensor([[[0.0, 0.0], [9.0, 9.0], [2.0, 0.0], [9.0, 9.0], [4.0, 2.0]]])
    mask = torch.tensor([[True, False, True, False, True]])
    filled = interpolate_missing(pos, mask)
    assert torch.allclose(filled[0, 1], torch.tensor([1.0, 0.0]))
    assert torch.allclose(filled[0, 3], torch.tensor([3.0, 1.0]))
    lead = interpolate_missing(pos, torch.tensor([[False, False, True, False, True]]))
    assert torch.allclose(lead[0, 0], torch.tensor([0.0, -2.0]))  # constant-velocity extrapolation
    one = interpolate_missing(pos, torch.tensor([[False, False, True, False, False]]))
    assert torch.allclose(one[0], torch.tensor([2.0, 0.0]).expand(5, 2))
    none = interpolate_missing(pos, torch.zeros(1, 5, dtype=torch.bool))
    assert (none == 0).all()


def test_upsample_passes_through_knots():
    pos = torch.cumsum(torch.randn(2, 4, 2), 1)
    dense = upsample(pos, 5)
    assert dense.shape == (2, 16, 2)
    assert torch.allclose(dense[:, ::5], pos, atol=1e-6)
