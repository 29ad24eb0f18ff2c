"""AgentFormer and its DLow stage: batching, padding, KL clamp, KV cache, gradients, size."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from data.batch import RasterMap, SceneBatch
from models.agentformer import AgentFormer, clamped_scene_kl
from models.dlow import AgentFormerDLow
from tests.factories import make_batch

TINY = dict(d_model=16, ff_dim=32, nhead=2, num_layers=2, z_dim=4, dec_mlp=[16], fut_len=6)


def tiny(use_map: bool = True, **kw) -> AgentFormer:
    torch.manual_seed(0)
    return AgentFormer(use_map=use_map, **{**TINY, **kw})


def one_scene(batch: SceneBatch, b: int, n: int) -> SceneBatch:
    """Scene b alone with its first n agents and no padding."""
    s = batch.index([b])
    per_agent = ("hist", "hist_mask", "fut", "fut_mask", "agent_mask", "pred_mask", "heading", "agent_type")
    return s.replace(**{k: getattr(s, k)[:, :n] for k in per_agent})


def fixed_z(batch: SceneBatch, k: int, z_dim: int, seed: int = 1, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch.batch_size, batch.num_agents, k, z_dim, generator=g).to(dtype)


@pytest.mark.parametrize("use_map", [False, True])
def test_batched_equals_one_scene_at_a_time(use_map: bool) -> None:
    counts = [4, 2, 3]
    batch = make_batch(3, agents_per_scene=counts, hist_len=4, fut_len=6, with_maps=use_map)
    # one agent with a missing early history step, to exercise the back-fill
    batch = batch.replace(
        hist_mask=batch.hist_mask.clone().index_put_(
            (torch.tensor(0), torch.tensor(1), torch.tensor(0)), torch.tensor(False)
        )
    )
    model = tiny(use_map).eval()
    z = fixed_z(batch, 3, TINY["z_dim"])
    with torch.no_grad():
        joint = model(batch, z=z).samples
        for b, n in enumerate(counts):
            alone = model(one_scene(batch, b, n), z=z[b : b + 1, :n]).samples
            torch.testing.assert_close(joint[b, :n], alone[0], atol=1e-5, rtol=0)


def test_padding_agents_change_nothing() -> None:
    batch = make_batch(2, agents_per_scene=[3, 2], hist_len=4, fut_len=6)
    extra = 3
    g = torch.Generator().manual_seed(5)

    def pad(x: torch.Tensor, fill: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, fill.to(x.dtype)], dim=1)

    b, _, h, _ = batch.hist.shape
    t = batch.fut_len
    padded = batch.replace(
        hist=pad(batch.hist, 50 * torch.randn(b, extra, h, 2, generator=g)),
        hist_mask=pad(batch.hist_mask, torch.ones(b, extra, h, dtype=torch.bool)),
        fut=pad(batch.fut, 50 * torch.randn(b, extra, t, 2, generator=g)),
        fut_mask=pad(batch.fut_mask, torch.ones(b, extra, t, dtype=torch.bool)),
        agent_mask=pad(batch.agent_mask, torch.zeros(b, extra, dtype=torch.bool)),
        pred_mask=pad(batch.pred_mask, torch.zeros(b, extra, dtype=torch.bool)),
        heading=pad(batch.heading, 3 * torch.randn(b, extra, h, generator=g)),
        agent_type=pad(batch.agent_type, torch.zeros(b, extra, dtype=torch.long)),
    )
    model = tiny().eval()
    z = fixed_z(padded, 2, TINY["z_dim"])
    with torch.no_grad():
        base = model(batch, z=z[:, : batch.num_agents]).samples
        more = model(padded, z=z).samples
    valid = batch.agent_mask
    torch.testing.assert_close(more[:, : batch.num_agents][valid], base[valid], atol=1e-5, rtol=0)


def test_loss_ignores_padding_agents() -> None:
    """Garbage in the padding changes neither the posterior nor any term of the training loss."""
    batch = make_batch(2, agents_per_scene=[3, 2], hist_len=4, fut_len=6)
    model = tiny().eval()
    model.rotate_scenes = False
    ctx = model.context(batch)
    fut = model.future_targets(batch, ctx.origin, None)
    q = model.posterior(ctx, fut, batch.fut_mask)
    garbage = batch.replace(
        hist=torch.where(batch.agent_mask[..., None, None], batch.hist, 99.0),
        fut=torch.where(batch.agent_mask[..., None, None], batch.fut, -99.0),
    )
    ctx2 = model.context(garbage)
    q2 = model.posterior(ctx2, model.future_targets(garbage, ctx2.origin, None), garbage.fut_mask)
    valid = batch.agent_mask
    for a, b in zip(q, q2, strict=True):
        torch.testing.assert_close(a[valid], b[valid], atol=1e-5, rtol=0)
    model.train()
    torch.manual_seed(3)
    clean = model.loss(batch)
    torch.manual_seed(3)
    dirty = model.loss(garbage)
    assert set(clean) == {"loss", "mse", "kld", "sample"}
    for key, value in clean.items():
        torch.testing.assert_close(dirty[key], value, atol=1e-5, rtol=1e-5)


def test_kl_clamp_is_per_scene() -> None:
    # scene 0: two agents with small KL; scene 1: one agent with large KL; scene 2 padding only
    q_mu = torch.zeros(3, 2, 3)
    q_mu[0] = 0.3
    q_mu[1, 0] = 2.0
    q_logvar = torch.full((3, 2, 3), -0.2)
    p_mu, p_logvar = torch.zeros(3, 2, 3), torch.zeros(3, 2, 3)
    agents = torch.tensor([[True, True], [True, False], [False, False]])
    kl = kl_divergence(Normal(q_mu, (0.5 * q_logvar).exp()), Normal(p_mu, (0.5 * p_logvar).exp())).sum(-1)
    scene0 = kl[0].mean()
    scene1 = kl[1, 0]
    assert scene0 < 2.0 < scene1
    expected = (torch.tensor(2.0) + scene1) / 2
    got = clamped_scene_kl(q_mu, q_logvar, p_mu, p_logvar, agents, 2.0)
    torch.testing.assert_close(got, expected)
    # clamping the batch mean instead would give a different number
    assert not torch.isclose(got, ((scene0 + scene1) / 2).clamp_min(2.0))


def test_kl_clamp_stops_gradient_of_small_kl_scenes() -> None:
    q_mu = torch.full((2, 1, 3), 0.1, requires_grad=True)
    with torch.no_grad():
        q_mu[1] = 3.0
    zeros = torch.zeros(2, 1, 3)
    clamped_scene_kl(q_mu, zeros, zeros, zeros, torch.ones(2, 1, dtype=torch.bool), 2.0).backward()
    assert torch.all(q_mu.grad[0] == 0) and torch.all(q_mu.grad[1] != 0)


def test_kv_cache_equals_uncached_eval_and_train() -> None:
    batch = make_batch(3, agents_per_scene=[4, 2, 3], hist_len=4, fut_len=6)
    model = tiny().eval()
    z = fixed_z(batch, 3, TINY["z_dim"])
    with torch.no_grad():
        ctx = model.context(batch)
        torch.testing.assert_close(
            model.decode(ctx, z, cache=True), model.decode(ctx, z, cache=False), atol=1e-5, rtol=0
        )
    # exact in training too (dropout off, so only the caching differs); gradients agree as well
    model = tiny(dropout=0.0).train()
    ctx = model.context(batch)
    cached = model.decode(ctx, z, cache=True)
    (g1,) = torch.autograd.grad(cached.square().sum(), model.dec_in.weight, retain_graph=True)
    uncached = model.decode(ctx, z, cache=False)
    (g2,) = torch.autograd.grad(uncached.square().sum(), model.dec_in.weight)
    torch.testing.assert_close(cached, uncached, atol=1e-5, rtol=0)
    torch.testing.assert_close(g1, g2, atol=1e-4, rtol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("use_map", [False, True])
def test_gradients_match_finite_differences(use_map: bool) -> None:
    batch = make_batch(2, agents_per_scene=[3, 2], hist_len=3, fut_len=4, seed=3)
    # bilinear sampling is only piecewise smooth; a smooth raster keeps its kinks below the FD tolerance
    r = torch.arange(batch.maps.image.shape[2], dtype=torch.float64)
    smooth = 0.5 + 0.5 * torch.sin(r[:, None] / 7.0) * torch.cos(r[None, :] / 5.0)
    image = torch.stack([smooth, smooth.T, 1 - smooth])[None].expand(batch.batch_size, -1, -1, -1)
    batch = batch.replace(
        hist=batch.hist.double(),
        fut=batch.fut.double(),
        heading=batch.heading.double(),
        origin=batch.origin.double(),
        maps=RasterMap(
            image=image, corner=batch.maps.corner.double(), size=batch.maps.size, scale=batch.maps.scale
        ),
    )
    model = tiny(use_map, fut_len=4).double().eval()
    z = fixed_z(batch, 2, TINY["z_dim"], dtype=torch.float64)
    weights = torch.randn(batch.batch_size, batch.num_agents, 2, 4, 2, dtype=torch.float64)

    def f(hist: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        return (model(batch.replace(hist=hist, heading=heading), z=z).samples * weights).sum()

    hist = batch.hist.clone().requires_grad_(True)
    heading = batch.heading.clone().requires_grad_(True)
    g_hist, g_head = torch.autograd.grad(f(hist, heading), (hist, heading))
    assert g_head.abs().sum() > 0 and g_hist[:, :, -1].abs().sum() > 0
    # the map CNN (bilinear crops, LeakyReLU) is only piecewise smooth in the crop pose: a tiny step
    eps = 1e-7 if use_map else 1e-6
    for x, g in ((hist, g_hist), (heading, g_head)):
        flat = x.detach().flatten()
        for i in range(flat.numel()):
            plus, minus = flat.clone(), flat.clone()
            plus[i] += eps
            minus[i] -= eps
            args = [hist.detach(), heading.detach()]
            idx = 0 if x is hist else 1
            args[idx] = plus.view_as(x)
            fp = f(*args)
            args[idx] = minus.view_as(x)
            fm = f(*args)
            fd = (fp - fm) / (2 * eps)
            assert abs(fd - g.flatten()[i]) <= 1e-5 * max(1.0, abs(fd)), (x is hist, i, fd, g.flatten()[i])


def test_parameter_count_matches_published() -> None:
    model = AgentFormer(use_map=True)  # nuScenes w/ map, paper sizes
    assert sum(p.numel() for p in model.parameters()) == 6_323_331


def test_initialisation_follows_the_original() -> None:
    """The original: one xavier_uniform_ over each stacked in-projection ([3D, D] for Q, K, V and [2D, D]
    for Q_self, K_self), zero biases, and N(0, 0.01) for the latent heads, the decoder MLP and output."""
    torch.manual_seed(0)
    model = AgentFormer(use_map=True)
    d = 256
    attentions = [m for m in model.modules() if m.__class__.__name__ == "AgentAwareAttention"]
    assert len(attentions) == 10  # 2 context-encoder layers; 2 x (self, cross) in the future encoder, decoder
    for att in attentions:
        for names, rows in ((("q_proj", "k_proj", "v_proj"), 3), (("q_self_proj", "k_self_proj"), 2)):
            weights = torch.cat([getattr(att, n).weight for n in names]).detach()
            bound = (6.0 / (d + rows * d)) ** 0.5
            assert float(weights.abs().max()) <= bound
            # uniform on [-bound, bound]: variance bound^2 / 3
            assert abs(float(weights.var()) - bound**2 / 3) < 0.05 * bound**2 / 3
            assert all(float(getattr(att, n).bias.abs().max()) == 0 for n in names)
    heads = [model.q_z_net, model.p_z_net, model.dec_out]
    heads += [m for m in model.dec_mlp.modules() if isinstance(m, torch.nn.Linear)]
    for lin in heads:
        assert abs(float(lin.weight.detach().std()) - 0.01) < 0.001 and float(lin.bias.abs().max()) == 0


def test_kl_free_bits_clamp_holds_in_the_training_loss() -> None:
    """With q = p (both heads zero: N(0, 1)) the unclamped KL is 0; the loss reports the clamp, 2."""
    batch = make_batch(3, agents_per_scene=[4, 2, 3], hist_len=4, fut_len=6)
    model = tiny().train()
    with torch.no_grad():
        for head in (model.q_z_net, model.p_z_net):
            head.weight.zero_()
            head.bias.zero_()
    torch.testing.assert_close(model.loss(batch)["kld"], torch.tensor(2.0))


def test_scene_origin_over_all_past_positions() -> None:
    """`scene_orig_all_past` (the original's ETH/UCY option): the origin is the mean over every agent's
    whole history, not over the current positions."""
    batch = make_batch(3, agents_per_scene=[4, 2, 3], hist_len=4, fut_len=6, with_maps=False)
    valid = batch.agent_mask[..., None, None].float()
    current = tiny(use_map=False).eval().context(batch).origin
    everything = tiny(use_map=False, scene_orig_all_past=True).eval().context(batch).origin
    torch.testing.assert_close(current, (batch.current * valid[..., 0]).sum(1) / valid[..., 0].sum(1))
    torch.testing.assert_close(everything, (batch.hist * valid).sum((1, 2)) / (valid.sum((1, 2)) * 4))
    assert not torch.allclose(current, everything)


def test_training_loss_backward_and_rotation() -> None:
    batch = make_batch(3, agents_per_scene=[4, 2, 3], hist_len=4, fut_len=6)
    model = tiny().train()
    losses = model.loss(batch)
    assert set(losses) == {"loss", "mse", "kld", "sample"}
    losses["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    # the augmentation turns positions (about the scene origin) and headings together; the map code comes
    # from agent-centric crops of the unrotated scene, so it does not change
    theta = torch.full((3,), 0.7)
    pos, heading, static, _ = model._inputs(batch, theta)
    pos0, heading0, static0, _ = model._inputs(batch, None)
    torch.testing.assert_close(heading, heading0 + 0.7)
    torch.testing.assert_close(pos.norm(dim=-1), pos0.norm(dim=-1))
    torch.testing.assert_close(static[..., 2:], static0[..., 2:])  # map code is rotation invariant


def _stage1_checkpoint(tmp_path, model: AgentFormer) -> str:
    path = tmp_path / "stage1.ckpt"
    torch.save({"state_dict": {f"predictor.{k}": v for k, v in model.state_dict().items()}}, path)
    return str(path)


def test_dlow_gives_k_distinct_samples_and_trains_only_qnet(tmp_path) -> None:
    stage1 = tiny()
    kwargs = {**TINY, "use_map": True}
    dlow = AgentFormerDLow(
        predictor=kwargs, predictor_ckpt=_stage1_checkpoint(tmp_path, stage1), num_samples=4, qnet_mlp=[16]
    )
    for k, v in stage1.state_dict().items():
        torch.testing.assert_close(dlow.predictor.state_dict()[k], v)
    batch = make_batch(2, agents_per_scene=[3, 2], hist_len=4, fut_len=6)
    dlow.eval()
    pred = dlow(batch, num_samples=4).samples
    assert pred.shape == (2, 3, 4, 6, 2)
    assert torch.equal(pred, dlow(batch).samples)  # deterministic codes
    valid = pred[batch.agent_mask]  # [M, K, T, 2]
    pair = (valid[:, :, None] - valid[:, None]).norm(dim=-1).mean(-1)  # [M, K, K]
    assert (pair + torch.eye(4) * 1e9).min() > 1e-4
    with pytest.raises(ValueError, match="model.num_samples"):
        dlow(batch, num_samples=5)

    dlow.train()
    assert not dlow.predictor.training
    before = {k: v.clone() for k, v in dlow.predictor.state_dict().items()}
    opt = torch.optim.Adam([g for group in dlow.param_groups(1e-2) for g in group["params"]], lr=1e-2)
    losses = dlow.loss(batch)
    assert set(losses) == {"loss", "kld", "diversity", "recon"}
    losses["loss"].backward()
    assert all(p.grad is None for p in dlow.predictor.parameters())
    qnet = [p for n, p in dlow.named_parameters() if not n.startswith("predictor.")]
    assert qnet and all(p.grad is not None and p.grad.abs().sum() > 0 for p in qnet)
    opt.step()
    for k, v in dlow.predictor.state_dict().items():
        torch.testing.assert_close(v, before[k])


def test_dlow_kl_clamp_holds_in_the_loss(tmp_path) -> None:
    """Codes z = 1 * eps + 0 against a N(0, 1) prior: the unclamped KL is 0, the loss reports the clamp."""
    stage1 = tiny()
    with torch.no_grad():
        stage1.p_z_net.weight.zero_()
        stage1.p_z_net.bias.zero_()
    dlow = AgentFormerDLow(
        predictor={**TINY, "use_map": True},
        predictor_ckpt=_stage1_checkpoint(tmp_path, stage1),
        num_samples=4,
        qnet_mlp=[16],
    )
    with torch.no_grad():
        for head, bias in ((dlow.q_A, 1.0), (dlow.q_b, 0.0)):
            head.weight.zero_()
            head.bias.fill_(bias)
    batch = make_batch(2, agents_per_scene=[3, 2], hist_len=4, fut_len=6)
    torch.testing.assert_close(dlow.train().loss(batch)["kld"], torch.tensor(10.0))


def test_dlow_requires_checkpoint() -> None:
    dlow = AgentFormerDLow(predictor={**TINY, "use_map": False}, num_samples=3, qnet_mlp=[16])
    with pytest.raises(ValueError, match="model.predictor_ckpt"):
        dlow(make_batch(1, with_maps=False, fut_len=6))


def test_varying_agents_reuses_fixed_map_codes_exactly() -> None:
    """Inside `varying_agents` only the varying agents' map patches are encoded; predictions and the
    gradient w.r.t. a varying agent's history equal the full computation."""
    batch = make_batch(3, agents_per_scene=[4, 2, 3], hist_len=4, fut_len=6, seed=2)
    model = tiny().eval()
    z = fixed_z(batch, 3, TINY["z_dim"])
    varying = torch.zeros_like(batch.agent_mask)
    varying[:, 1] = True
    shift = torch.zeros_like(batch.hist)
    shift[:, 1] = 0.7  # the varying agent moves (and so does its map crop)
    calls = []
    model.map_cnn.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))

    def run() -> tuple[torch.Tensor, torch.Tensor]:
        hist = (batch.hist + shift).requires_grad_(True)
        out = model(batch.replace(hist=hist), z=z).samples
        return out.detach(), torch.autograd.grad(out.square().sum(), hist)[0]

    full_out, full_grad = run()
    assert calls == [int(batch.agent_mask.sum())]
    with model.varying_agents(batch, varying):
        assert calls[-1] == int(batch.agent_mask.sum())  # the fixed agents' codes, once on entry
        fast_out, fast_grad = run()
        assert calls[-1] == 3  # one varying agent per scene
        other_map = batch.replace(maps=batch.maps.index(slice(None)))
        model(other_map, z=z)
        assert calls[-1] == int(batch.agent_mask.sum())  # another map: the promise does not apply
    # equal up to float32 summation order (the conv runs on 3 patches instead of 9)
    torch.testing.assert_close(fast_out, full_out, atol=1e-4, rtol=0)
    torch.testing.assert_close(fast_grad[:, 1], full_grad[:, 1], atol=1e-4, rtol=1e-4)
    assert model._fixed_map is None


def test_attacks_give_the_same_result_with_and_without_fixed_map_codes(monkeypatch) -> None:
    from advdo.advdo import AdvDO
    from advdo.search import Search
    from models.base import Predictor

    batch = make_batch(4, 5, hist_len=4, fut_len=6, seed=1)
    model = tiny(num_samples=3)
    for attack in (AdvDO(steps=3), Search(bounds="physical", steps=3)):
        fast = attack(model, batch)
        with monkeypatch.context() as m:
            m.setattr(AgentFormer, "varying_agents", Predictor.varying_agents)
            slow = attack(model, batch)
        torch.testing.assert_close(fast.batch.hist, slow.batch.hist, atol=1e-5, rtol=0)
        assert torch.equal(fast.diagnostics["best_step"], slow.diagnostics["best_step"])
