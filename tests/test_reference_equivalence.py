"""Reference equivalence: our models against numbers produced by the official implementations.

The expected values in `tests/fixtures/` were computed once, in a scratch directory outside this repository,
by running the official code; none of it is copied here, only its numbers (inputs, weights, outputs).

AgentFormer (`agentformer_reference.pt`): github.com/Khrylx/AgentFormer at the commit stored in the
fixture's `meta`. A tiny nuScenes-style config (d_model 16, FFN 32, 2 heads, 2 layers per stack, z 4,
decoder MLP [24, 12], map CNN on 48 px patches -> 8, 4 past / 6 future frames, `pos_concat`,
`sn_out_type: norm`, learned prior) was built with the official `AgentFormer`, its parameters replaced by
seeded values (uniform +-1.5/sqrt(fan_in), LayerNorm 1 +- 0.2 noise; the official init makes the heads
~0.01 and would hide errors) rounded to int8 mantissas times a power of two (exact in float32, stored as
int8), and run in float64 in eval mode on one 3-agent scene whose tensors came from the official
preprocessor's `PreMotion` / `FutureMotion` (one agent misses its oldest past frame, another a future
frame). Map patches were fed to the official map encoder through a stub of `get_cropped_maps` (the crop
itself is not compared). Compared: map codes, prior and posterior (mu, logvar), the KL and its clamped
loss, decoded samples for fixed z (`mode="infer"`) and the posterior-mean reconstruction
(`mode="recon"`). The official weights were renamed to ours: `in_proj_weight` rows -> `q_proj`, `k_proj`,
`v_proj`; `in_proj_weight_self` rows -> `q_self_proj`, `k_self_proj`; `multihead_attn` -> `cross_attn`;
`linear1/2` -> `ffn.0/3`; `input_fc`, `pos_encoder.fc`, `out_mlp.affine_layers.i`, `out_fc` ->
`{ctx,fut,dec}_in`, `{..}_time.fc`, `dec_mlp.2i`, `dec_out`.

Trajectron++ (`trajectron_reference.pt`): github.com/StanfordASL/Trajectron-plus-plus at the commit in the
fixture's `meta`: the official `Unicycle.integrate_samples` / `integrate_distribution` (initial-heading
network stubbed to 0) and `GMM2D.log_prob` on fixed controls and Gaussians. The full Trajectron++ model is
not compared: its inputs come from the official `Environment` / scene-graph pipeline and model registrar.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from torch.distributions import MultivariateNormal

from data.batch import VEHICLE, RasterMap, SceneBatch
from models.agentformer import AgentFormer, clamped_scene_kl, gaussian_kl
from models.trajectron import (
    POSITION_VARIANCE_FLOOR,
    SMALL_YAW_RATE,
    gaussian_log_prob,
    unicycle_distribution,
    unicycle_rollout,
)

FIXTURES = Path(__file__).parent / "fixtures"
ATOL = 1e-5


def load(name: str) -> dict:
    return torch.load(FIXTURES / name, weights_only=True)


# ----------------------------------------------------------------------------------------------------
# AgentFormer
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def agentformer_ref() -> dict:
    return load("agentformer_reference.pt")


def reference_model(ref: dict, dtype: torch.dtype) -> AgentFormer:
    model = AgentFormer(**ref["config"])
    state = {k: q.double() * 2.0 ** -ref["state_dict_exp"][k] for k, q in ref["state_dict_q"].items()}
    model.load_state_dict(state, strict=True)
    return model.to(dtype).eval()


def reference_batch(ref: dict, dtype: torch.dtype, pad: int) -> tuple[SceneBatch, torch.Tensor]:
    """The fixture's scene as a one-scene SceneBatch, with `pad` garbage padding agents appended, and the
    map patches [1, N, 3, P, P] that stand in for the crop."""
    inp = ref["inputs"]
    n = inp["hist"].shape[0]
    g = torch.Generator().manual_seed(3)

    def extend(x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.bool:
            fill = torch.zeros(pad, *x.shape[1:], dtype=torch.bool)
        else:
            fill = (torch.randn(pad, *x.shape[1:], generator=g) * 50).to(x.dtype)
        return torch.cat([x, fill])[None]

    agent_mask = extend(torch.ones(n, dtype=torch.bool))
    patches = extend(inp["patches_u8"].double() / 255.0).clamp(0, 1).to(dtype)
    maps = RasterMap(
        image=torch.zeros(1, 3, 4, 4), corner=torch.zeros(1, 2), size=torch.tensor([[4, 4]]), scale=3.0
    )
    batch = SceneBatch(
        hist=extend(inp["hist"]).to(dtype),
        hist_mask=extend(inp["hist_mask"]),
        fut=extend(inp["fut"]).to(dtype),
        fut_mask=extend(inp["fut_mask"]),
        agent_mask=agent_mask,
        pred_mask=agent_mask.clone(),
        heading=extend(inp["heading"]).to(dtype),
        agent_type=torch.full((1, n + pad), VEHICLE, dtype=torch.long),
        origin=torch.zeros(1, 2, dtype=dtype),
        dt=inp["dt"],
        maps=maps,
    )
    return batch, patches


@pytest.fixture
def fixed_patches(monkeypatch: pytest.MonkeyPatch) -> Callable[[torch.Tensor], None]:
    """Make the model's map crop return given patches: the official crop comes from its own data loader."""

    def use(patches: torch.Tensor) -> None:
        def select_patches(self, centers, headings, select, **crop):
            return patches.to(centers.dtype)[select]

        monkeypatch.setattr(RasterMap, "select_patches", select_patches)

    return use


@pytest.mark.parametrize(
    "dtype, pad", [(torch.float64, 0), (torch.float32, 0), (torch.float64, 2)], ids=["f64", "f32", "padded"]
)
def test_agentformer_matches_official(
    agentformer_ref: dict, fixed_patches: Callable[[torch.Tensor], None], dtype: torch.dtype, pad: int
) -> None:
    """Every stage equals the official one: float64 is the tight check (measured ~1e-14), float32 is what
    training runs (measured ~4e-6 m on the samples), `padded` adds garbage padding agents to the scene."""
    ref, exp = agentformer_ref, agentformer_ref["expected"]
    model = reference_model(ref, dtype)
    batch, patches = reference_batch(ref, dtype, pad)
    fixed_patches(patches)
    n = exp["prior_mu"].shape[0]
    z = ref["inputs"]["z"].to(dtype)
    z = torch.cat([z, torch.zeros(pad, *z.shape[1:], dtype=dtype)])[None]

    def close(actual: torch.Tensor, expected: torch.Tensor) -> None:
        torch.testing.assert_close(actual.double(), expected, atol=ATOL, rtol=0)

    with torch.no_grad():
        close(model.map_cnn(patches[0, :n]), exp["map_code"])
        ctx = model.context(batch)
        close(ctx.origin[0], exp["scene_origin"])
        p_mu, p_logvar = model.prior(ctx)
        close(p_mu[0, :n], exp["prior_mu"])
        close(p_logvar[0, :n], exp["prior_logvar"])
        fut = model.future_targets(batch, ctx.origin, None)
        q_mu, q_logvar = model.posterior(ctx, fut, batch.fut_mask)
        close(q_mu[0, :n], exp["post_mu"])
        close(q_logvar[0, :n], exp["post_logvar"])
        close(gaussian_kl(q_mu, q_logvar, p_mu, p_logvar)[0, :n], exp["kl"])
        kld = clamped_scene_kl(q_mu, q_logvar, p_mu, p_logvar, batch.agent_mask, model.kl_clip)
        close(kld, exp["kld_loss"])
        close(model(batch, z=z).samples[0, :n], exp["samples"])
        metres = model.traj_scale * model.decode(ctx, z, cache=False) + ctx.origin[:, None, None, None]
        close(metres[0, :n], exp["samples"])
        recon = model.traj_scale * model.decode(ctx, q_mu[:, :, None]) + ctx.origin[:, None, None, None]
        close(recon[0, :n, 0], exp["recon"])


# ----------------------------------------------------------------------------------------------------
# Trajectron++: dynamics and Gaussian log-likelihood
# ----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trajectron_ref() -> dict:
    return load("trajectron_reference.pt")


def test_unicycle_matches_official(trajectron_ref: dict) -> None:
    """Integrated means and linearised position covariances equal the official Unicycle's. Only yaw rates
    above SMALL_YAW_RATE: below 1e-2 rad/s the official keeps the heading fixed (a straight line), ours
    integrates the turn (series expansion), e.g. 1.6 m apart after 6 s at 10 m/s and 0.009 rad/s."""
    inp, exp = trajectron_ref["inputs"], trajectron_ref["expected"]
    initial = inp["initial"].double()  # [M, 4] (x, y, heading, speed)
    controls = inp["controls"].double()  # [M, K, T, 2] (yaw rate, acceleration)
    assert controls[..., 0].abs().min() > SMALL_YAW_RATE  # the branches the two share
    k = controls.shape[1]
    start = initial[:, None].expand(-1, k, -1)
    positions = unicycle_rollout(start, controls, inp["dt"])[..., :2]
    torch.testing.assert_close(positions, exp["samples"].double(), atol=ATOL, rtol=0)
    mean, cov = unicycle_distribution(start, controls, inp["control_cov"].double(), inp["dt"])
    torch.testing.assert_close(mean, exp["dist_mean"].double(), atol=ATOL, rtol=0)
    torch.testing.assert_close(cov, exp["dist_cov"].double(), atol=ATOL, rtol=0)


def test_gaussian_log_prob_matches_official_gmm2d(trajectron_ref: dict) -> None:
    """One-component official GMM2D log-likelihoods; ours adds a variance floor, so it gets cov - floor."""
    inp, exp = trajectron_ref["inputs"], trajectron_ref["expected"]
    cov = inp["gmm_cov"].double()
    unfloored = cov - POSITION_VARIANCE_FLOOR * torch.eye(2, dtype=cov.dtype)
    log_p = gaussian_log_prob(inp["gmm_x"].double(), inp["gmm_mean"].double(), unfloored)
    torch.testing.assert_close(log_p, exp["gmm_log_prob"].double(), atol=ATOL, rtol=0)


def test_gaussian_log_prob_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    n = 64
    sigma = torch.exp(torch.randn(n, 2, generator=g, dtype=torch.float64))
    rho = torch.rand(n, generator=g, dtype=torch.float64) * 1.9 - 0.95  # strongly correlated too
    off = rho * sigma[:, 0] * sigma[:, 1]
    cov = torch.stack(
        [torch.stack([sigma[:, 0] ** 2, off], -1), torch.stack([off, sigma[:, 1] ** 2], -1)], -2
    )
    mean = torch.randn(n, 2, generator=g, dtype=torch.float64) * 3
    x = mean + torch.randn(n, 2, generator=g, dtype=torch.float64) * sigma * 2
    floored = cov + POSITION_VARIANCE_FLOOR * torch.eye(2, dtype=torch.float64)
    expected = MultivariateNormal(mean, covariance_matrix=floored).log_prob(x)
    torch.testing.assert_close(gaussian_log_prob(x, mean, cov), expected, atol=1e-10, rtol=0)


def closed_form_unicycle(
    x0: float, y0: float, phi0: float, v0: float, w: float, a: float, t: float
) -> tuple[float, float, float, float]:
    """Constant yaw rate w and acceleration a from (x0, y0, phi0, v0): phi = phi0 + w t, v = v0 + a t and
    the position integrals of v cos(phi), v sin(phi) by parts (w != 0)."""
    phi, v = phi0 + w * t, v0 + a * t
    x = x0 + (v * math.sin(phi) - v0 * math.sin(phi0)) / w + a * (math.cos(phi) - math.cos(phi0)) / w**2
    y = y0 - (v * math.cos(phi) - v0 * math.cos(phi0)) / w + a * (math.sin(phi) - math.sin(phi0)) / w**2
    return x, y, phi, v


def test_unicycle_quarter_turn_by_hand() -> None:
    """From the origin heading +x at 2 m/s, yaw rate pi rad/s and 1 m/s^2 for 0.5 s: a quarter turn.
    By hand: x = 2.5 / pi - 1 / pi^2, y = 2 / pi + 1 / pi^2, heading pi / 2, speed 2.5."""
    f64 = torch.float64
    out = unicycle_rollout(
        torch.tensor([0.0, 0.0, 0.0, 2.0], dtype=f64), torch.tensor([[math.pi, 1.0]], dtype=f64), 0.5
    )
    pi = math.pi
    expected = torch.tensor([[2.5 / pi - 1 / pi**2, 2 / pi + 1 / pi**2, pi / 2, 2.5]], dtype=torch.float64)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


@pytest.mark.parametrize("w", [0.4, -1.3, 3e-3], ids=["left", "right", "small-yaw-rate"])
def test_unicycle_rollout_matches_closed_form(w: float) -> None:
    """Constant controls over 8 steps of 0.5 s: every step equals the closed form at t = (k + 1) dt (the
    small yaw rate exercises the series branch; its error is O(w^3))."""
    x0, y0, phi0, v0, a, dt, steps = 3.0, -2.0, 0.7, 6.0, -0.5, 0.5, 8
    start = torch.tensor([x0, y0, phi0, v0], dtype=torch.float64)
    controls = torch.tensor([[w, a]] * steps, dtype=torch.float64)
    out = unicycle_rollout(start, controls, dt)
    expected = torch.tensor(
        [closed_form_unicycle(x0, y0, phi0, v0, w, a, (k + 1) * dt) for k in range(steps)],
        dtype=torch.float64,
    )
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)
