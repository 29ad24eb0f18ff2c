"""Trajectron++: dynamics, batching, padding, differentiability, loss and sampling."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from data.batch import PEDESTRIAN, SceneBatch
from models.trajectron import (
    LATENT_VALUES,
    Trajectron,
    unicycle_jacobians,
    unicycle_step,
)
from tests.factories import make_batch


def mixed_batch(with_maps: bool = True, seed: int = 0, dtype: torch.dtype = torch.float32) -> SceneBatch:
    """Vehicles and pedestrians, a late-appearing agent, agents close enough to be neighbours."""
    batch = make_batch(batch_size=3, num_agents=5, hist_len=4, fut_len=6, with_maps=with_maps, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    # pull every scene together so that attention radii include neighbours
    hist = batch.hist * 0.3
    fut = batch.fut * 0.3
    agent_type = batch.agent_type.clone()
    agent_type[:, 1::2] = PEDESTRIAN
    hist_mask = batch.hist_mask.clone()
    hist_mask[0, 2, :2] = False  # appears late
    hist_mask[1, 0, 1] = False  # a gap
    fut_mask = batch.fut_mask.clone()
    fut_mask[2, 0, -2:] = False
    heading = batch.heading + 0.05 * torch.randn(batch.heading.shape, generator=g)
    out = batch.replace(
        hist=hist, fut=fut, agent_type=agent_type, hist_mask=hist_mask, fut_mask=fut_mask, heading=heading
    )
    if dtype != torch.float32:
        maps = out.maps
        out = out.replace(hist=out.hist.to(dtype), fut=out.fut.to(dtype), heading=out.heading.to(dtype))
        if maps is not None:
            out = out.replace(maps=maps.__class__(maps.image, maps.corner.to(dtype), maps.size, maps.scale))
    return out


def small_model(use_map: bool = True, fut_len: int = 6, seed: int = 0) -> Trajectron:
    torch.manual_seed(seed)
    return Trajectron(fut_len=fut_len, num_samples=5, use_map=use_map)


# --- dynamics ---------------------------------------------------------------------------------------


def random_states_controls(n: int = 64, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = torch.cat(
        [
            torch.randn(n, 2, generator=g),
            torch.rand(n, 1, generator=g) * 6 - 3,
            torch.rand(n, 1, generator=g) * 12,
        ],
        -1,
    ).double()
    control = torch.cat(
        [torch.randn(n, 1, generator=g) * 0.5, torch.randn(n, 1, generator=g) * 2], -1
    ).double()
    control[: n // 4, 0] *= 1e-2  # yaw rates in the first-order branch
    return state, control


def test_unicycle_step_matches_fine_integration() -> None:
    dt, sub = 0.5, 4000
    state, control = random_states_controls()
    exact = unicycle_step(state, control, dt)
    fine = state.clone()
    h = dt / sub
    for _ in range(sub):  # midpoint rule of x' = v cos(phi), y' = v sin(phi), phi' = w, v' = a
        phi_mid = fine[:, 2] + control[:, 0] * h / 2
        v_mid = fine[:, 3] + control[:, 1] * h / 2
        fine = torch.stack(
            [
                fine[:, 0] + v_mid * torch.cos(phi_mid) * h,
                fine[:, 1] + v_mid * torch.sin(phi_mid) * h,
                fine[:, 2] + control[:, 0] * h,
                fine[:, 3] + control[:, 1] * h,
            ],
            -1,
        )
    torch.testing.assert_close(exact, fine, atol=1e-5, rtol=0)


def test_unicycle_jacobians_match_autograd() -> None:
    dt = 0.5
    state, control = random_states_controls(n=16, seed=3)
    jac_state, jac_control = unicycle_jacobians(state, control, dt)
    for i in range(state.shape[0]):
        js, jc = torch.autograd.functional.jacobian(
            lambda s, u: unicycle_step(s, u, dt), (state[i], control[i])
        )
        torch.testing.assert_close(jac_state[i], js, atol=1e-8, rtol=1e-6)
        torch.testing.assert_close(jac_control[i], jc, atol=1e-8, rtol=1e-6)


def decoded_most_likely(model: Trajectron, batch: SceneBatch, node_type: str):
    """Rows, context and most-likely controls of one node type, through the model's own pieces."""
    sub = model.models[node_type]
    rows = model._rows(batch, node_type)
    node = model._features(batch, rows, node_type)
    x = sub.encode(node)
    z = F.one_hot(model.clip_logits(sub.prior_logits(x)).argmax(-1, keepdim=True), LATENT_VALUES).to(x.dtype)
    _, _, controls = sub.decode(x, node["present"], z, sample=False)
    return rows, node, x, controls


def fine_unicycle(state: torch.Tensor, controls: torch.Tensor, dt: float, sub: int = 200) -> torch.Tensor:
    """Positions [M, T, 2] of x' = v cos(phi), y' = v sin(phi), phi' = w, v' = a by the midpoint rule,
    controls (w, a) [M, T, 2] held over each step: an integrator independent of the model's."""
    x, y, phi, v = (c.clone() for c in state.unbind(-1))
    h = dt / sub
    out = []
    for step in range(controls.shape[1]):
        w, a = controls[:, step].unbind(-1)
        for _ in range(sub):
            phi_mid, v_mid = phi + w * h / 2, v + a * h / 2
            x, y = x + v_mid * torch.cos(phi_mid) * h, y + v_mid * torch.sin(phi_mid) * h
            phi, v = phi + w * h, v + a * h
        out.append(torch.stack([x, y], -1))
    return torch.stack(out, 1)


def test_predictions_are_dynamically_consistent() -> None:
    """Most-likely outputs are the decoded control means integrated from the observed state: vehicles by
    the unicycle from the current position, the observed speed |p_H - p_(H-1)| / dt and the observed
    heading plus the learned correction (checked with an independent integrator); pedestrians as
    velocities (displacement / dt = control)."""
    batch = mixed_batch()
    model = small_model().eval()
    with torch.no_grad():
        pred = model(batch, mode="most_likely").samples  # [B, N, 1, T, 2]
        b, n = batch.agent_mask.shape
        flat = pred.reshape(b * n, -1, 2)
        dt = batch.dt

        rows, node, x, controls = decoded_most_likely(model, batch, "VEHICLE")
        hist = batch.hist.reshape(b * n, -1, 2)[rows]
        speed = (hist[:, -1] - hist[:, -2]).norm(dim=-1) / dt
        observed = batch.heading[:, :, -1].reshape(-1)[rows]
        correction = model.models["VEHICLE"].heading_correction(torch.cat([x, observed[:, None]], -1))
        heading = observed + torch.tanh(correction).squeeze(-1)
        start = batch.current.reshape(b * n, 2)[rows]
        initial = torch.stack([start[:, 0], start[:, 1], heading, speed], -1)
        assert (batch.hist_mask.reshape(b * n, -1)[rows][:, -2:]).all()  # both last steps observed
        torch.testing.assert_close(flat[rows], fine_unicycle(initial, controls[:, 0], dt), atol=1e-3, rtol=0)

        rows, _, _, controls = decoded_most_likely(model, batch, "PEDESTRIAN")
        start = batch.current.reshape(b * n, 2)[rows]
        positions = torch.cat([start[:, None], flat[rows]], 1)
        torch.testing.assert_close(
            (positions[:, 1:] - positions[:, :-1]) / dt, controls[:, 0], atol=1e-4, rtol=0
        )


# --- batching and padding ------------------------------------------------------------------------------


@pytest.mark.parametrize("use_map", [False, True])
def test_batched_equals_one_scene_at_a_time(use_map: bool) -> None:
    batch = mixed_batch(with_maps=use_map)
    model = small_model(use_map=use_map).eval()
    with torch.no_grad():
        batched = model(batch, mode="most_likely").samples
        for i in range(batch.batch_size):
            alone = model(batch.index([i]), mode="most_likely").samples
            torch.testing.assert_close(batched[i : i + 1], alone, atol=1e-5, rtol=1e-5)
            # and with the scene's padding removed
            count = int(batch.agent_mask[i].sum())
            trimmed = batch.index([i])
            trimmed = trimmed.replace(
                **{
                    name: getattr(trimmed, name)[:, :count]
                    for name in (
                        "hist",
                        "hist_mask",
                        "fut",
                        "fut_mask",
                        "agent_mask",
                        "pred_mask",
                        "heading",
                        "agent_type",
                    )
                }
            )
            torch.testing.assert_close(
                batched[i : i + 1, :count], model(trimmed, mode="most_likely").samples, atol=1e-5, rtol=1e-5
            )


def with_padding(batch: SceneBatch, extra: int, seed: int) -> SceneBatch:
    """Append `extra` padding agents with arbitrary (finite) values next to the real ones."""
    g = torch.Generator().manual_seed(seed)
    b = batch.batch_size

    def cat(name: str, filler: torch.Tensor) -> torch.Tensor:
        return torch.cat([getattr(batch, name), filler.to(getattr(batch, name).dtype)], dim=1)

    h, t = batch.hist_len, batch.fut_len
    return batch.replace(
        hist=cat("hist", batch.current[:, :1, None] + torch.randn(b, extra, h, 2, generator=g)),
        hist_mask=cat("hist_mask", torch.rand(b, extra, h, generator=g) > 0.3),
        fut=cat("fut", torch.randn(b, extra, t, 2, generator=g) * 5),
        fut_mask=cat("fut_mask", torch.ones(b, extra, t, dtype=torch.bool)),
        agent_mask=cat("agent_mask", torch.zeros(b, extra, dtype=torch.bool)),
        pred_mask=cat("pred_mask", torch.zeros(b, extra, dtype=torch.bool)),
        heading=cat("heading", torch.randn(b, extra, h, generator=g)),
        agent_type=cat("agent_type", torch.randint(0, 2, (b, extra), generator=g)),
    )


def test_padding_agents_change_nothing() -> None:
    batch = mixed_batch()
    model = small_model().eval()
    n = batch.num_agents
    padded = with_padding(batch, extra=3, seed=5)
    hist = padded.hist.clone().requires_grad_(True)
    out = model(padded.replace(hist=hist), mode="most_likely").samples
    with torch.no_grad():
        ref = model(batch, mode="most_likely").samples
    real = batch.agent_mask[:, :, None, None, None]
    # float32 sums over a wider agent axis may round differently (a few ulp); leaking pads is far larger
    torch.testing.assert_close(
        torch.where(real, out[:, :n], 0), torch.where(real, ref, 0), atol=1e-5, rtol=1e-6
    )
    (grad,) = torch.autograd.grad((out[:, :n] * real).sum(), hist)
    assert grad[:, n:].abs().max() == 0
    assert grad[:, :n].abs().max() > 0
    # the training loss ignores them too
    model.train()
    torch.manual_seed(1)
    loss_ref = model.loss(batch)
    torch.manual_seed(1)
    loss_pad = model.loss(padded)
    for key in ("nll", "kl", "mi"):
        torch.testing.assert_close(loss_pad[key], loss_ref[key], atol=1e-5, rtol=1e-5)


# --- differentiability ------------------------------------------------------------------------------


def test_gradients_match_finite_differences() -> None:
    batch = mixed_batch(with_maps=True, dtype=torch.float64)
    model = small_model(use_map=True).double().eval()
    weights = torch.randn(batch.batch_size, batch.num_agents, 1, batch.fut_len, 2, dtype=torch.float64)

    def objective(hist: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        return (model(batch.replace(hist=hist, heading=heading), mode="most_likely").samples * weights).sum()

    hist = batch.hist.clone().requires_grad_(True)
    heading = batch.heading.clone().requires_grad_(True)
    grad_hist, grad_heading = torch.autograd.grad(objective(hist, heading), (hist, heading))
    assert grad_hist.abs().max() > 0 and grad_heading.abs().max() > 0
    eps = 1e-6
    entries = [(0, 0, 3, 0), (0, 1, 2, 1), (1, 2, 3, 1), (2, 3, 0, 0), (1, 0, 3, 0)]
    with torch.no_grad():
        for idx in entries:
            plus, minus = batch.hist.clone(), batch.hist.clone()
            plus[idx] += eps
            minus[idx] -= eps
            fd = (objective(plus, batch.heading) - objective(minus, batch.heading)) / (2 * eps)
            torch.testing.assert_close(fd, grad_hist[idx], atol=1e-6, rtol=1e-5)
        for idx in [(0, 0, 3), (1, 2, 2), (2, 0, 3)]:
            plus, minus = batch.heading.clone(), batch.heading.clone()
            plus[idx] += eps
            minus[idx] -= eps
            fd = (objective(batch.hist, plus) - objective(batch.hist, minus)) / (2 * eps)
            torch.testing.assert_close(fd, grad_heading[idx], atol=1e-6, rtol=1e-5)


def test_neighbours_influence_predictions() -> None:
    """Edge encoders are live: a neighbour's history moves another agent's prediction."""
    batch = mixed_batch(with_maps=False)
    model = small_model(use_map=False).eval()
    hist = batch.hist.clone().requires_grad_(True)
    out = model(batch.replace(hist=hist), mode="most_likely").samples
    (grad,) = torch.autograd.grad(out[0, 0].sum(), hist)
    assert grad[0, 1:].abs().max() > 0
    assert grad[1:].abs().max() == 0


# --- loss, schedules, optimiser groups ------------------------------------------------------------------


@pytest.mark.slow
def test_loss_decreases_on_a_fixed_batch() -> None:
    batch = mixed_batch(with_maps=False)
    model = small_model(use_map=False)
    model.iteration.fill_(5000)  # annealing finished: a stationary objective
    optim = torch.optim.Adam(model.param_groups(3e-3), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = model.loss(batch)["loss"]
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert sum(losses[-5:]) / 5 < sum(losses[:5]) / 5 - 1.0


def test_iteration_counter_and_annealing() -> None:
    batch = mixed_batch(with_maps=False)
    model = small_model(use_map=False)
    assert "iteration" in model.state_dict()
    first = model.loss(batch)
    assert int(model.iteration) == 1
    model.eval()
    model.loss(batch)
    assert int(model.iteration) == 1
    assert float(first["kl_weight"]) < 2.0
    model.iteration.fill_(400)
    assert model.current_kl_weight() == pytest.approx(50.0)
    model.iteration.fill_(2000)
    assert model.current_kl_weight() == pytest.approx(100.0, rel=1e-4)
    assert model.current_logit_clip() == pytest.approx(5.0, rel=1e-4)
    restored = small_model(use_map=False, seed=1)
    restored.load_state_dict(model.state_dict())
    assert int(restored.iteration) == 2000


def constant_velocity_scene(
    start: torch.Tensor, velocity: torch.Tensor, agent_type: list[int], h: int = 4, t: int = 6
) -> SceneBatch:
    """One fully observed scene of agents moving from `start` [n, 2] at constant `velocity` [n, 2] (m/s),
    headed along their velocity, dt 0.5 s."""
    dt, n = 0.5, start.shape[0]
    steps = torch.arange(h + t, dtype=torch.float32)[:, None] * dt
    pos = start[:, None] + velocity[:, None] * steps  # [n, H + T, 2]
    heading = torch.atan2(velocity[:, 1], velocity[:, 0])[:, None].expand(-1, h)
    ones = torch.ones(1, n, dtype=torch.bool)
    return SceneBatch(
        hist=pos[None, :, :h],
        hist_mask=torch.ones(1, n, h, dtype=torch.bool),
        fut=pos[None, :, h:],
        fut_mask=torch.ones(1, n, t, dtype=torch.bool),
        agent_mask=ones,
        pred_mask=ones,
        heading=heading[None].clone(),
        agent_type=torch.tensor([agent_type]),
        origin=torch.zeros(1, 2),
        dt=dt,
    )


def test_kl_floor_and_log_likelihood_clip() -> None:
    """Inputs where both bounds bind: q = p (zero latent heads: KL 0, floored at 0.07) and a decoder that
    predicts the true constant velocity with tiny variance (per-step log-likelihood ~7.4 > 6, clipped)."""
    t = 6
    velocity = torch.tensor([1.0, 0.5])
    start = torch.tensor([[0.0, 0.0], [2.0, 1.0], [-1.0, 3.0]])
    batch = constant_velocity_scene(start, velocity.expand(3, -1), [PEDESTRIAN] * 3, t=t)
    torch.manual_seed(0)
    model = Trajectron(fut_len=t, node_types=["PEDESTRIAN"]).eval()
    sub = model.models["PEDESTRIAN"]
    with torch.no_grad():
        for head in (sub.posterior, sub.prior, sub.control_mean, sub.control_log_sigma, sub.control_corr):
            head.weight.zero_()
            head.bias.zero_()
        sub.control_mean.bias.copy_(velocity)  # single integrator: the control is the velocity
        sub.control_log_sigma.bias.fill_(-8.0)
    out = model.loss(batch)
    torch.testing.assert_close(out["kl"], torch.tensor(0.07))
    torch.testing.assert_close(out["nll"], torch.tensor(-6.0 * t))
    model.log_likelihood_clip = 100.0
    assert float(model.loss(batch)["nll"]) < -7.0 * t  # the unclipped value lies above the clip


def test_param_groups_give_the_map_encoder_its_own_lr() -> None:
    model = small_model(use_map=True)
    groups = model.param_groups(3e-3)
    assert [g["lr"] for g in groups] == [3e-3, 8e-4]
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == len(list(model.parameters()))
    map_ids = {id(p) for p in model.models["VEHICLE"].map_encoder.parameters()}
    assert {id(p) for p in groups[1]["params"]} == map_ids
    assert len(small_model(use_map=False).param_groups(1e-3)) == 1


# --- sampling --------------------------------------------------------------------------------------------


def test_sampling_modes() -> None:
    batch = mixed_batch()
    model = small_model().eval()
    with torch.no_grad():
        pred = model(batch)
        assert pred.samples.shape == (3, batch.num_agents, 5, batch.fut_len, 2)
        torch.testing.assert_close(pred.probs.sum(-1), torch.ones(3, batch.num_agents))
        real = batch.agent_mask
        spread = (pred.samples - pred.samples[:, :, :1]).abs().amax(dim=(2, 3, 4))
        assert (spread[real] > 0).all()
        assert model(batch, num_samples=20).samples.shape[2] == 20
        ml = model(batch, num_samples=20, mode="most_likely")
        assert ml.samples.shape[2] == 1
        torch.testing.assert_close(ml.samples, model(batch, mode="most_likely").samples)
        pad = ~batch.agent_mask
        stay = batch.current[:, :, None, None].expand_as(pred.samples)
        assert torch.equal(pred.samples[pad], stay[pad])
    with pytest.raises(ValueError, match="mode"):
        model(batch, mode="best")


def test_config_errors_name_the_key() -> None:
    batch = mixed_batch(with_maps=False)
    with pytest.raises(ValueError, match="model.node_types"):
        Trajectron(fut_len=6, node_types=["VEHICLE"])(batch)
    with pytest.raises(ValueError, match="model.use_map"):
        Trajectron(fut_len=6, use_map=True)(batch)
    with pytest.raises(ValueError, match="model.fut_len"):
        Trajectron(fut_len=12).loss(batch)
    with pytest.raises(ValueError, match="model.attention_radius"):
        Trajectron(attention_radius={"VEHICLE": {"VEHICLE": 30.0}})


def test_config_instantiates_an_eth_ucy_model() -> None:
    """conf/model/trajectron.yaml with the ETH/UCY overrides trains and predicts on pedestrians."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    model_cfg = OmegaConf.load("conf/model/trajectron.yaml")
    cfg = OmegaConf.create(
        {"data": {"fut_len": 12, "num_samples": 20, "has_maps": False}, "model": model_cfg}
    )
    cfg.model.node_types = ["PEDESTRIAN"]
    cfg.model.attention_radius.PEDESTRIAN.PEDESTRIAN = 3.0
    model = instantiate(cfg.model)
    batch = make_batch(batch_size=2, num_agents=4, hist_len=8, fut_len=12, dt=0.4, with_maps=False, seed=2)
    batch = batch.replace(
        hist=batch.hist * 0.1, fut=batch.fut * 0.1, agent_type=torch.full_like(batch.agent_type, PEDESTRIAN)
    )
    out = model.loss(batch)
    out["loss"].backward()
    assert torch.isfinite(out["loss"])
    model.eval()
    with torch.no_grad():
        assert model(batch).samples.shape == (2, batch.num_agents, 20, 12, 2)


def test_varying_agents_reuses_fixed_map_codes_exactly() -> None:
    """Inside `varying_agents` only the varying vehicles' patches are encoded; the most-likely
    predictions and the gradient w.r.t. a varying agent's history equal the full computation."""
    batch = mixed_batch()
    model = small_model().eval()
    varying = torch.zeros_like(batch.agent_mask)
    varying[:, 0] = True  # vehicles (agent 0 of each scene)
    shift = torch.zeros_like(batch.hist)
    shift[:, 0] = 0.5
    calls = []
    model.models["VEHICLE"].map_encoder.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))

    def run() -> tuple[torch.Tensor, torch.Tensor]:
        hist = (batch.hist + shift).requires_grad_(True)
        out = model(batch.replace(hist=hist), mode="most_likely").samples
        return out.detach(), torch.autograd.grad(out.square().sum(), hist)[0]

    full_out, full_grad = run()
    vehicles = calls[-1]
    with model.varying_agents(batch, varying):
        fast_out, fast_grad = run()
        assert calls[-1] == int((varying & model._present(batch, "VEHICLE")).sum()) < vehicles
    torch.testing.assert_close(fast_out, full_out, atol=1e-4, rtol=0)
    torch.testing.assert_close(fast_grad[:, 0], full_grad[:, 0], atol=1e-4, rtol=1e-4)
    assert model._fixed_maps == {}


# --- fidelity to the original release (official int_ee_me config, trajectron/model/mgcvae.py) -----------


def test_map_cnn_sees_patches_in_minus_one_to_one() -> None:
    """The original feeds `map * 2 - 1` to the CNN: non-drivable pixels are -1, drivable ones +1."""
    batch = mixed_batch(with_maps=True)
    model = small_model(use_map=True).eval()
    seen = []
    model.models["VEHICLE"].map_encoder.convs[0].register_forward_hook(lambda m, i, o: seen.append(i[0]))
    with torch.no_grad():
        model(batch, mode="most_likely")
    patches = seen[0]
    assert float(patches.min()) == -1.0 and float(patches.max()) == 1.0


def test_future_encoder_gives_the_posterior_the_final_h_and_c_of_both_directions() -> None:
    """q(z|x, y) reads [h_f, h_b, c_f, c_b] (128-d): the original's `unpack_RNN_state` of a bidirectional
    nn.LSTM whose forward state starts from the present state and whose backward state starts at zero."""
    batch = mixed_batch(with_maps=False)
    model = small_model(use_map=False).eval()
    sub = model.models["VEHICLE"]
    rows = model._rows(batch, "VEHICLE", batch.fut_mask.all(-1))
    node = model._features(batch, rows, "VEHICLE")
    b, n = batch.agent_mask.shape
    future = (batch.fut - batch.current[:, :, None]).reshape(b * n, batch.fut_len, 2)[rows] / 80.0
    mask = torch.ones(future.shape[:2], dtype=torch.bool)
    code = sub.encode_future(node, future, mask)
    assert code.shape == (rows.numel(), 128)
    assert sub.posterior.in_features == sub.x_dim + 128

    lstm = torch.nn.LSTM(2, 32, batch_first=True, bidirectional=True)
    with torch.no_grad():
        for suffix, cell in (("", sub.future_fwd.cell), ("_reverse", sub.future_bwd.cell)):
            for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                getattr(lstm, f"{name}_l0{suffix}").copy_(getattr(cell, name))
        present = node["present"]
        h0 = torch.stack([sub.future_h0(present), torch.zeros(rows.numel(), 32)])
        c0 = torch.stack([sub.future_c0(present), torch.zeros(rows.numel(), 32)])
        _, (h_n, c_n) = lstm(future, (h0, c0))
        unpacked = torch.cat([h_n, c_n], 0).permute(1, 0, 2).reshape(rows.numel(), -1)
    torch.testing.assert_close(code, unpacked, atol=1e-6, rtol=1e-5)


def two_vehicles_and_a_pedestrian() -> SceneBatch:
    """Agents 0 and 1: vehicles at different constant velocities and headings; agent 2: a pedestrian.
    Every agent is within every attention radius of every other."""
    vel = torch.tensor([[6.0, 0.0], [3.0, 4.0], [0.0, 1.0]])  # m/s
    start = torch.tensor([[0.0, 0.0], [0.0, 5.0], [2.0, -3.0]])
    return constant_velocity_scene(start, vel, [0, 0, PEDESTRIAN])


def test_neighbour_states_are_relative_to_the_node_on_shared_dimensions() -> None:
    """The original subtracts the node's current state from its neighbours' on the dimensions both types
    share: position, velocity, acceleration, and for vehicle-vehicle edges heading and heading rate."""
    batch = two_vehicles_and_a_pedestrian()
    model = small_model(use_map=False, fut_len=6).eval()
    vel = torch.tensor([[6.0, 0.0], [3.0, 4.0], [0.0, 1.0]])
    heading = torch.atan2(vel[:, 1], vel[:, 0])
    node = model._features(batch, torch.tensor([0]), "VEHICLE")  # vehicle 0 as the node
    vv = node["neighbours_VEHICLE"][0, -1]  # its one vehicle neighbour (1), current step
    torch.testing.assert_close(vv[:2], (batch.current[0, 1] - batch.current[0, 0]) / 30.0)
    torch.testing.assert_close(vv[2:4], (vel[1] - vel[0]) / 15.0)  # velocity relative, vehicle std
    torch.testing.assert_close(vv[4:6], torch.zeros(2))  # constant velocities: no relative acceleration
    torch.testing.assert_close(vv[6], (heading[1] - heading[0]) / math.pi)
    vp = node["neighbours_PEDESTRIAN"][0, -1]  # the pedestrian seen from vehicle 0: 6 dims
    assert vp.shape == (6,)
    torch.testing.assert_close(vp[2:4], (vel[2] - vel[0]) / 2.0)  # pedestrian velocity std 2 m/s
    ped = model._features(batch, torch.tensor([2]), "PEDESTRIAN")
    pv = ped["neighbours_VEHICLE"][0, -1]  # both vehicles seen from the pedestrian: 8 dims, summed
    torch.testing.assert_close(pv[2:4], (vel[0] + vel[1] - 2 * vel[2]) / 15.0)
    # a pedestrian has no heading: the vehicles' headings enter as they are (sum of the two)
    torch.testing.assert_close(pv[6], (heading[0] + heading[1]) / math.pi)


def test_latent_logits_are_clipped_in_training_only() -> None:
    model = small_model(use_map=False)
    model.iteration.fill_(0)  # clip 0.05 at the start of the schedule
    logits = torch.linspace(-3.0, 3.0, LATENT_VALUES)[None]
    model.train()
    assert float(model.clip_logits(logits).abs().max()) == pytest.approx(model.current_logit_clip())
    model.eval()
    torch.testing.assert_close(model.clip_logits(logits), logits - logits.mean())


def test_dropout_follows_the_edge_influence_attention() -> None:
    """In training the combined edge influence (the first 32 entries of x) is dropped out (p 0.25) after
    the attention, as in the original; dropout before it alone would zero far fewer entries."""
    batch = mixed_batch(with_maps=False)
    batch = batch.replace(hist=batch.hist * 0.2)  # everybody within every radius: no all-zero encodings
    model = small_model(use_map=False).train()
    rows = model._rows(batch, "VEHICLE")
    node = model._features(batch, rows, "VEHICLE")
    assert node["has_VEHICLE"].all() and node["has_PEDESTRIAN"].all()
    torch.manual_seed(0)
    zeros = torch.stack(
        [(model.models["VEHICLE"].encode(node)[:, :32] == 0).float().mean() for _ in range(200)]
    )
    assert 0.2 < float(zeros.mean()) < 0.3


def test_sampled_outputs_integrate_a_fresh_draw_not_the_fed_back_controls() -> None:
    """The original feeds one draw of each step's control Gaussian back to the decoder and integrates
    another (`a_dist.rsample()`); the integrated controls are still distributed as N(mean, cov)."""
    batch = mixed_batch(with_maps=False)
    model = small_model(use_map=False).eval()
    sub = model.models["PEDESTRIAN"]
    decoded = []
    original_decode = sub.decode

    def recording_decode(*args, **kwargs):
        out = original_decode(*args, **kwargs)
        decoded.append(out)
        return out

    sub.decode = recording_decode
    with torch.no_grad():
        torch.manual_seed(0)
        samples = model(batch, num_samples=400, mode="z_mode").samples  # one z per agent: one mean path
    mean, cov, fed_back = decoded[0]
    rows = model._rows(batch, "PEDESTRIAN")
    b, n = batch.agent_mask.shape
    start = batch.current.reshape(b * n, 1, 1, 2)[rows]
    positions = torch.cat([start.expand(-1, 400, 1, -1), samples.reshape(b * n, 400, -1, 2)[rows]], 2)
    controls = (positions[:, :, 1:] - positions[:, :, :-1]) / batch.dt  # single integrator: velocities
    assert (controls - fed_back).abs().max() > 1e-2  # not the fed-back draw
    # standardised residuals of the integrated controls: zero mean, unit variance per coordinate
    chol = torch.linalg.cholesky(cov + 1e-9 * torch.eye(2))
    white = torch.linalg.solve_triangular(chol, (controls - mean)[..., None], upper=False).squeeze(-1)
    assert float(white.mean().abs()) < 0.02
    torch.testing.assert_close(white.reshape(-1, 2).var(0), torch.ones(2), atol=0.05, rtol=0)


def test_test_time_modes_follow_the_original_flags() -> None:
    """gmm_mode: control means (deterministic given z); z_mode: one z for every sample; most_likely: both;
    full_dist: all 25 latent values decoded for every sample."""
    batch = mixed_batch(with_maps=False)
    model = small_model(use_map=False).eval()
    sub = model.models["VEHICLE"]
    latents = []
    original_decode = sub.decode

    def recording_decode(x, present, z, sample):
        latents.append((z, sample))
        return original_decode(x, present, z, sample)

    sub.decode = recording_decode
    with torch.no_grad():
        ml = model(batch, mode="most_likely").samples
        torch.manual_seed(0)
        z_mode = model(batch, num_samples=8, mode="z_mode").samples
        z, sample = latents[-1]
        assert sample and (z == z[:, :1]).all()  # the most likely z for every sample, controls sampled
        spread = (z_mode - z_mode[:, :, :1]).abs().amax(dim=(2, 3, 4))
        assert (spread[batch.agent_mask] > 0).all()
        torch.manual_seed(0)
        gmm = model(batch, num_samples=8, mode="gmm_mode").samples
        z, sample = latents[-1]
        assert not sample
        same_z = (z[:, :, None] == z[:, None]).all(-1)  # [M, K, K]
        rows = model._rows(batch, "VEHICLE")
        b, n = batch.agent_mask.shape
        paths = gmm.reshape(b * n, 8, -1)[rows]
        gap = (paths[:, :, None] - paths[:, None]).abs().amax(-1)
        assert (gap[same_z] < 1e-5).all()  # the same z gives the same (mean) trajectory
        most_likely_z = sub.prior_logits(sub.encode(model._features(batch, rows, "VEHICLE"))).argmax(-1)
        hit = (z.argmax(-1) == most_likely_z[:, None]).nonzero()
        assert hit.numel() > 0
        ml_paths = ml.reshape(b * n, 1, -1)[rows]
        torch.testing.assert_close(paths[hit[:, 0], hit[:, 1]], ml_paths[hit[:, 0], 0], atol=1e-5, rtol=0)
        torch.manual_seed(0)
        full = model(batch, num_samples=3, mode="full_dist").samples
        z, sample = latents[-1]
        assert full.shape[2] == 3 and z.shape[1] == 3 * LATENT_VALUES and sample
        torch.testing.assert_close(z.sum(1), torch.full((z.shape[0], LATENT_VALUES), 3.0))
    with pytest.raises(ValueError, match="model.predict_mode"):
        Trajectron(fut_len=6, predict_mode="best")


def test_full_dist_first_step_is_the_prior_weighted_mixture() -> None:
    """full_dist: each step's control is drawn from the 25-component mixture weighted by p(z|x); the first
    step's mean over many samples is the p-weighted mean of the components' first-step means."""
    batch = mixed_batch(with_maps=False).index([0])
    batch = batch.replace(agent_type=torch.full_like(batch.agent_type, PEDESTRIAN))
    torch.manual_seed(0)
    model = Trajectron(fut_len=6, node_types=["PEDESTRIAN"]).eval()
    sub = model.models["PEDESTRIAN"]
    rows = model._rows(batch, "PEDESTRIAN")
    k = 400
    with torch.no_grad():
        node = model._features(batch, rows, "PEDESTRIAN")
        x = sub.encode(node)
        p = torch.softmax(model.clip_logits(sub.prior_logits(x)), -1)  # [M, 25]
        z = torch.eye(LATENT_VALUES).expand(rows.numel(), -1, -1)
        mean, _, _ = sub.decode(x, node["present"], z, sample=False)
        expected = (p[..., None] * mean[:, :, 0]).sum(1)  # [M, 2]
        torch.manual_seed(0)
        samples = model(batch, num_samples=k, mode="full_dist").samples
    b, n = batch.agent_mask.shape
    start = batch.current.reshape(b * n, 1, 2)[rows]
    first = (samples.reshape(b * n, k, -1, 2)[rows, :, 0] - start) / batch.dt  # [M, K, 2] velocities
    standard_error = first.std(1) / math.sqrt(k)
    assert ((first.mean(1) - expected).abs() <= 4 * standard_error).all()
    # per-step component draws: the first-step spread includes the spread of the component means
    between = (p[..., None] * (mean[:, :, 0] - expected[:, None]) ** 2).sum(1)
    assert (first.var(1) >= 0.8 * between).all()


def test_recipes_clip_gradients_by_value_and_rotate_scenes_like_the_original() -> None:
    from tests.helpers import compose_config

    for experiment in ("trajectron_nuscenes", "trajectron_eth"):
        cfg = compose_config("train", [f"experiment={experiment}"])
        assert cfg.trainer.gradient_clip_algorithm == "value" and cfg.trainer.gradient_clip_val == 1.0
        assert cfg.data.train_rotation_deg == 15
