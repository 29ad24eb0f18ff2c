"""Test-time defences (models/defence.py): the noise and its statistics, batching of the copies, the
aggregation, gradients, trajectory smoothing's definition, the shared raster, the Hydra group in eval.py,
and honest evaluation (EOT sees fresh noise, beats plain PGD; frozen noise is refused)."""

import contextlib
import copy
import json
import logging
import math

import pytest
import torch
from hydra.utils import instantiate

from advdo.adaptive import Adaptive
from advdo.advdo import AdvDO
from advdo.losses import l_obj
from eval import attack_configs, build_predictor, evaluate
from models.agentformer import AgentFormer
from models.base import Prediction, check_predictor
from models.constant_velocity import ConstantVelocity
from models.defence import (
    NOISES,
    RandomizedSmoothing,
    RepeatedRaster,
    TrajectorySmoothing,
    anomaly_score,
    check_attacks,
    defended,
)
from models.lstm import LSTMPredictor
from tests.factories import make_batch
from tests.helpers import compose_config
from trainers.module import load_predictor

LSTM_CKPT = "pretrained/lstm_nuscenes.ckpt"
SMALL_AGENTFORMER = dict(d_model=64, ff_dim=128, nhead=4, num_layers=1, dec_mlp=[128, 64])


class Spy(ConstantVelocity):
    """Constant velocity that records every batch it is called with (and, with `jitter`, returns K
    different samples with random probs, so that averaging is visible)."""

    def __init__(self, jitter: float = 0.0) -> None:
        super().__init__(12, 5)
        self.jitter = jitter
        self.calls, self.outputs = [], []

    def forward(self, batch, num_samples=None):
        self.calls.append(batch)
        out = super().forward(batch, num_samples)
        if self.jitter:
            samples = out.samples + self.jitter * torch.randn_like(out.samples)
            out = Prediction(samples=samples, probs=torch.softmax(torch.randn_like(out.probs), -1))
        self.outputs.append(out)
        return out


def masked_batch(seed=3):
    """make_batch with one unobserved history step and one unscored real agent."""
    batch = make_batch(4, 5, seed=seed)
    hist_mask, pred_mask = batch.hist_mask.clone(), batch.pred_mask.clone()
    hist_mask[0, 1, 0] = False
    pred_mask[1, 2] = False
    return batch.replace(hist_mask=hist_mask, pred_mask=pred_mask)


def copies_of(seen, n):
    """[N, B, ...] views of the copies' hist and heading in a recorded batch of N * B scenes."""
    return seen.hist.reshape(n, -1, *seen.hist.shape[1:]), seen.heading.reshape(
        n, -1, *seen.heading.shape[1:]
    )


# --- randomized smoothing: the noise ------------------------------------------------------------------


@pytest.mark.parametrize("agents", ["scored", "all"])
def test_position_noise_has_std_sigma_on_observed_steps_only(agents):
    batch, n, sigma = masked_batch(), 200, 0.3
    spy = Spy()
    RandomizedSmoothing(spy, sigma=sigma, copies=n, agents=agents)(batch)
    (seen,) = spy.calls
    hist, heading = copies_of(seen, n)
    noise = hist - batch.hist
    smoothed = batch.agent_mask & (batch.pred_mask if agents == "scored" else True)
    noised = batch.hist_mask & smoothed[..., None]
    assert noise[:, ~noised].abs().max() == 0  # unobserved steps, padding (and unscored agents) untouched
    assert abs(noise[:, noised].std().item() - sigma) < 0.01  # ~30,000 draws: std error ~0.0013
    assert abs(noise[:, noised].mean().item()) < 0.01
    assert not torch.equal(hist[0], hist[1])  # every copy its own draw
    assert torch.equal(heading, batch.heading.expand_as(heading))  # positions only, as Schumann et al.
    repeated = batch.index(torch.arange(batch.batch_size).repeat(n))
    for name in ("fut", "fut_mask", "hist_mask", "agent_mask", "pred_mask", "agent_type"):
        assert torch.equal(getattr(seen, name), getattr(repeated, name)), name
    assert isinstance(seen.maps, RepeatedRaster) and seen.maps.base is batch.maps
    assert seen.scene_name == batch.scene_name * n


def test_noise_is_fresh_at_every_call_and_follows_the_global_seed():
    batch = make_batch(3, 4, with_maps=False, seed=4)
    for noise in NOISES:
        model = RandomizedSmoothing(ConstantVelocity(12, 5), sigma=0.2, copies=4, noise=noise)
        torch.manual_seed(5)
        first, second = model(batch).samples, model(batch).samples
        torch.manual_seed(5)
        again = model(batch).samples
        assert not torch.allclose(first, second), noise  # fresh noise per call (EOT, seeded eval draws)
        assert torch.equal(first, again), noise  # from torch's global generator


def test_control_noise_moves_the_current_position_by_sigma_along_and_across_track():
    batch = make_batch(4, 4, with_maps=False, seed=5)
    n, sigma = 1000, 0.3
    model = RandomizedSmoothing(
        ConstantVelocity(12, 5), sigma=sigma, copies=n, noise="controls", agents="all"
    )
    torch.manual_seed(0)
    hist, heading = model.noisy_histories(batch)
    change, real = hist - batch.hist, batch.agent_mask
    theta = batch.heading[..., -1]
    forward = torch.stack([torch.cos(theta), torch.sin(theta)], -1)
    left = torch.stack([-torch.sin(theta), torch.cos(theta)], -1)
    along = (change[..., -1, :] * forward).sum(-1).std(0)[real]  # per agent, over the copies
    across = (change[..., -1, :] * left).sum(-1).std(0)[real]
    assert (along - sigma).abs().max() < 0.05 and (across - sigma).abs().max() < 0.05
    assert change[..., 0, :].abs().max() == 0  # integrated from the fitted oldest state
    assert change[:, ~batch.hist_mask].abs().max() == 0  # padding stays padding

    def chord(h):  # direction of the last observed step
        d = h[..., -1, :] - h[..., -2, :]
        return torch.atan2(d[..., 1], d[..., 0])

    turn = torch.remainder(chord(hist) - chord(batch.hist) + math.pi, 2 * math.pi) - math.pi
    dheading = (heading - batch.heading)[..., -1]
    # bicycle-model copies: the heading turns with the motion (positions noise leaves it fixed)
    assert torch.corrcoef(torch.stack([turn[:, real].flatten(), dheading[:, real].flatten()]))[0, 1] > 0.85


# --- randomized smoothing: batching and aggregation ---------------------------------------------------


def test_copies_are_batched_into_one_call_and_averaged_per_sample_index():
    batch, n = make_batch(3, 4, seed=6), 7
    spy = Spy(jitter=0.5)
    out = RandomizedSmoothing(spy, sigma=0.2, copies=n)(batch, num_samples=3)
    assert len(spy.calls) == 1  # one predictor call, never a loop over copies or scenes
    (seen,), (inner,) = spy.calls, spy.outputs
    assert seen.batch_size == n * batch.batch_size
    b = batch.batch_size
    assert torch.equal(seen.fut[b : 2 * b], batch.fut)  # copy-major: row c * B + s is scene s
    samples = inner.samples.reshape(n, b, *inner.samples.shape[1:])
    assert out.samples.shape == (b, batch.num_agents, 3, 12, 2)
    assert torch.allclose(out.samples, samples.mean(0))  # sample k = mean over copies of their sample k
    assert torch.allclose(out.probs, inner.probs.reshape(n, b, *inner.probs.shape[1:]).mean(0))
    assert torch.allclose(out.probs.sum(-1), torch.ones(b, batch.num_agents))


def test_a_map_model_sees_each_copys_own_scene_raster():
    """The shared raster (RepeatedRaster) gives a map model what N materialised rasters would."""
    batch, n = make_batch(3, 4, seed=7), 3
    torch.manual_seed(0)
    inner = AgentFormer(use_map=True, fut_len=12, **SMALL_AGENTFORMER).eval()
    model = RandomizedSmoothing(inner, sigma=0.2, copies=n)
    with torch.no_grad():
        torch.manual_seed(1)
        out = model(batch).samples
        torch.manual_seed(1)
        hist, heading = model.noisy_histories(batch)
        rows = torch.arange(batch.batch_size).repeat(n)
        materialised = batch.index(rows).replace(hist=hist.flatten(0, 1), heading=heading.flatten(0, 1))
        expected = inner(materialised).samples.reshape(n, batch.batch_size, *out.shape[1:]).mean(0)
    assert torch.allclose(out, expected, atol=1e-5)


def test_repeated_raster_equals_the_materialised_repeat():
    batch, n = make_batch(3, 4, seed=8), 4
    maps = batch.rotated(torch.tensor([0.0, 0.4, -1.0])).maps
    shared, full = RepeatedRaster.of(maps, n), maps.index(torch.arange(3).repeat(n))
    torch.manual_seed(0)
    centers, headings = torch.randn(3 * n, 5, 2) * 20, torch.randn(3 * n, 5)
    assert torch.equal(shared.patches(centers, headings), full.patches(centers, headings))
    select = torch.rand(3 * n, 5) > 0.4
    assert torch.equal(
        shared.select_patches(centers, headings, select), full.select_patches(centers, headings, select)
    )
    points = torch.randn(3 * n, 5, 6, 2) * 60
    assert torch.equal(shared.is_drivable(points), full.is_drivable(points))
    assert torch.equal(shared.is_set(points, 1), full.is_set(points, 1))
    picked = shared.index(torch.tensor([1, 7, 10]))
    assert torch.equal(picked.image, full.index(torch.tensor([1, 7, 10])).image)
    assert shared.float_image(torch.float32) is maps.float_image(torch.float32)  # one conversion, shared
    assert torch.equal(
        shared.rotated(torch.full((3 * n,), 0.3)).corner, full.rotated(torch.full((3 * n,), 0.3)).corner
    )


# --- gradients and the predictor protocol -------------------------------------------------------------


@pytest.mark.parametrize("noise", NOISES)
def test_gradients_reach_the_history_through_the_noise(noise):
    batch = make_batch(3, 4, with_maps=False, seed=9)
    hist = batch.hist.clone().requires_grad_(True)
    out = RandomizedSmoothing(ConstantVelocity(12, 5), sigma=0.2, copies=5, noise=noise)(
        batch.replace(hist=hist)
    )
    (grad,) = torch.autograd.grad(out.samples[batch.pred_mask].sum(), hist)
    assert torch.isfinite(grad).all()
    assert (grad[batch.pred_mask][:, -1].abs().sum(-1) > 0).all()  # every scored agent's current position


@pytest.mark.parametrize(
    "wrap",
    [
        lambda p: RandomizedSmoothing(p, sigma=0.2, copies=3),
        lambda p: RandomizedSmoothing(p, sigma=0.2, copies=3, noise="controls"),
        lambda p: TrajectorySmoothing(p),
    ],
    ids=["positions", "controls", "trajectory"],
)
def test_defended_lstm_keeps_the_predictor_protocol(wrap):
    """models.conformance: shapes, frame, gradients, padding, unobserved steps, determinism, attack
    hygiene and the loss (the wrapped model's)."""
    torch.manual_seed(0)
    check_predictor(wrap(LSTMPredictor(hist_len=4, fut_len=12, num_samples=5)))


class CachesOthers(ConstantVelocity):
    """Constant velocity shifted by half the second history step's offset from the current position;
    inside `varying_agents` the other agents' second step comes from the batch the hook was given (a model
    that precomputes from the others' whole history)."""

    def __init__(self) -> None:
        super().__init__(12, 5)
        self.cache = None

    @contextlib.contextmanager
    def varying_agents(self, batch, varying):
        self.cache = (batch.hist[:, :, 1], varying)
        try:
            yield
        finally:
            self.cache = None

    def forward(self, batch, num_samples=None):
        out = super().forward(batch, num_samples)
        second = batch.hist[:, :, 1]
        if self.cache is not None:
            cached, varying = self.cache
            second = torch.where(varying[..., None], second, cached)
        shift = 0.5 * (second - batch.current)
        return Prediction(samples=out.samples + shift[:, :, None, None], probs=out.probs)


def test_trajectory_smoothing_passes_on_varying_agents():
    """The wrapped model's varying_agents hook gets the smoothed batch, so the promise still holds
    (models.conformance checks inside == outside the hook): for a model that caches from the others'
    whole history, and for AgentFormer (caches their map codes)."""
    check_predictor(CachesOthers())
    check_predictor(TrajectorySmoothing(CachesOthers()))
    torch.manual_seed(0)
    check_predictor(TrajectorySmoothing(AgentFormer(use_map=True, fut_len=12, **SMALL_AGENTFORMER)))


def test_wrapper_keeps_the_wrapped_models_attributes():
    inner = AgentFormer(use_map=True, fut_len=12, num_samples=7, **SMALL_AGENTFORMER)
    for model in (RandomizedSmoothing(inner, copies=2), TrajectorySmoothing(inner)):
        assert model.default_num_samples == 7 and model.use_map and model.fut_len == 12
        assert model.trainable and model.predictor is inner
        batch = make_batch(2, 3, seed=10)
        with torch.no_grad():
            assert model.eval()(batch).samples.shape[2] == 7
        torch.manual_seed(3)
        loss = model.train().loss(batch)["loss"]
        torch.manual_seed(3)
        assert torch.equal(loss, inner.loss(batch)["loss"])  # a test-time defence: the model's own loss
    with pytest.raises(AttributeError):
        RandomizedSmoothing(inner).no_such_attribute  # noqa: B018


# --- trajectory smoothing -----------------------------------------------------------------------------


def test_trajectory_smoothing_is_the_three_point_moving_average():
    batch = make_batch(3, 4, hist_len=6, seed=11)
    hist_mask, heading = batch.hist_mask.clone(), batch.heading.clone()
    hist_mask[0, 1, 2] = False  # an agent with a missing step is left alone (as Zhang et al.)
    heading[1, 0] = torch.tensor([3.0, 3.1, -3.1, -3.0, 3.12, -3.05])  # turning across +-pi
    batch = batch.replace(hist_mask=hist_mask, heading=heading)
    spy = Spy()
    TrajectorySmoothing(spy)(batch)
    (seen,) = spy.calls
    full = batch.agent_mask & batch.hist_mask.all(-1)
    h, out = batch.hist, seen.hist
    for t in range(1, 5):
        expected = (h[:, :, t - 1] + h[:, :, t] + h[:, :, t + 1]) / 3
        assert torch.allclose(out[:, :, t][full], expected[full])
    assert torch.equal(out[:, :, [0, -1]], h[:, :, [0, -1]])  # oldest and current step kept
    assert torch.equal(out[~full], h[~full])  # missing step, padding: unchanged
    assert (out[full][:, 1:-1] != h[full][:, 1:-1]).any()
    turned = seen.heading[1, 0]
    assert torch.allclose(turned[[0, -1]], heading[1, 0, [0, -1]])
    assert (torch.cos(turned) < -0.95).all()  # still pointing along -x: averaged unwrapped, not through 0
    unwrapped = (3.1 + (2 * math.pi - 3.1) + (2 * math.pi - 3.0)) / 3  # step 2's neighbours, unwrapped
    assert torch.allclose(turned[2], torch.tensor(unwrapped - 2 * math.pi))  # near the input's -3.1


def test_detection_smooths_only_anomalous_histories():
    """detect_threshold (Zhang et al.'s --smooth 3): the acceleration-variance score decides."""
    t = torch.arange(4.0)
    accelerating = torch.stack([t + 0.3 * t**2, torch.zeros(4)], -1)  # constant acceleration: score 0
    zigzag = torch.stack([2 * t, 0.4 * torch.tensor([0.0, 1.0, -1.0, 1.0])], -1)
    batch = make_batch(1, 2, seed=12, agents_per_scene=[2])
    batch = batch.replace(hist=torch.stack([accelerating, zigzag])[None])
    score = anomaly_score(batch.hist)[0]
    # by hand: zigzag steps v = (2, .4), (2, -.8), (2, .8); a = (0, -1.2), (0, 1.6); mean a = (0, .2)
    assert score[0] < 1e-9
    assert torch.allclose(score[1], torch.tensor((1.4**2 + 1.4**2) / 2 / ((4.16 + 4.64 + 4.64) / 2)))
    spy = Spy()
    TrajectorySmoothing(spy, detect_threshold=0.02)(batch)
    seen = spy.calls[0].hist[0]
    assert torch.equal(seen[0], accelerating)  # smoothing would move it (by a / 3), detection spares it
    assert torch.allclose(seen[1, 1], zigzag[:3].mean(0)) and torch.equal(seen[1, [0, 3]], zigzag[[0, 3]])


# --- configuration: the Hydra group and eval.py --------------------------------------------------------


def test_hydra_defence_group_wraps_the_eval_predictor(tmp_path):
    cfg = compose_config("eval", ["defence=randomized_smoothing", "defence.sigma=0.1"], output_dir=tmp_path)
    model = build_predictor(cfg)
    assert isinstance(model, RandomizedSmoothing) and isinstance(model.predictor, ConstantVelocity)
    assert (model.sigma, model.copies, model.noise, model.agents) == (0.1, 20, "positions", "scored")
    cfg = compose_config("eval", ["defence=trajectory_smoothing"], output_dir=tmp_path)
    assert isinstance(build_predictor(cfg), TrajectorySmoothing)
    assert isinstance(build_predictor(compose_config("eval", [], output_dir=tmp_path)), ConstantVelocity)
    # any checkpoint: the released LSTM, weights as loaded without the defence
    overrides = [f"ckpt_path={LSTM_CKPT}", "defence=randomized_smoothing", "defence.noise=controls"]
    model = build_predictor(compose_config("eval", overrides, output_dir=tmp_path))
    plain, _ = load_predictor(LSTM_CKPT)
    assert isinstance(model.predictor, LSTMPredictor) and model.noise == "controls"
    for name, value in plain.state_dict().items():
        assert torch.equal(model.predictor.state_dict()[name], value), name


@pytest.mark.parametrize(
    "override, message",
    [
        ("defence.sigma=-1", "defence.sigma must be > 0"),
        ("defence.sigma=0", "defence.sigma must be > 0"),
        ("defence.copies=0", "defence.copies must be >= 1"),
        ("defence.noise=velocity", "defence.noise must be one of"),
        ("defence.agents=some", "defence.agents must be one of"),
    ],
)
def test_bad_defence_config_names_the_key(override, message, tmp_path):
    cfg = compose_config("eval", ["defence=randomized_smoothing", override], output_dir=tmp_path)
    with pytest.raises(ValueError, match=message):
        build_predictor(cfg)


def test_bad_trajectory_smoothing_config_names_the_key():
    with pytest.raises(ValueError, match="defence.detect_threshold must be null or >= 0"):
        defended(
            ConstantVelocity(), {"_target_": "models.defence.TrajectorySmoothing", "detect_threshold": -1}
        )
    with pytest.raises(ValueError, match="needs histories of >= 3 steps"):
        TrajectorySmoothing(ConstantVelocity())(make_batch(1, 2, hist_len=2))


def test_eval_end_to_end_with_a_defence(tmp_path):
    overrides = [
        "data.num_test=8",
        "data.eval_batch_size=8",
        "eval.max_batches=1",
        "eval.figures=0",
        "logger=none",
        "attacks=[none,opt_init]",
        "+attack_overrides.opt_init.steps=2",
        "+attack_overrides.opt_init.eot=2",
        "defence=randomized_smoothing",
        "defence.copies=3",
    ]
    results = evaluate(compose_config("eval", overrides, output_dir=tmp_path))
    assert set(results) == {"none", "opt_init"} and results["opt_init"]["attacked"] > 0
    assert json.loads((tmp_path / "robustness.json").read_text()) == results
    assert "defence: RandomizedSmoothing(sigma=0.25, copies=3" in (tmp_path / "robustness.md").read_text()


# --- honest evaluation ---------------------------------------------------------------------------------


def test_adaptive_eot_candidate_sees_fresh_noise_at_every_draw_and_step(tmp_path):
    """conf/attack/adaptive.yaml's EOT candidate against the defence: no two predictor calls (E draws per
    step, every step) see the same noise on the agents the attack does not move."""
    cfg = compose_config("eval", ["attacks=[adaptive]"], output_dir=tmp_path)
    adaptive = instantiate(attack_configs(cfg)["adaptive"])
    run = copy.copy(dict(adaptive.runs)["opt_init_eot/0"])
    assert run.eot > 1
    run.steps = 3  # the configured attack, shortened
    batch = make_batch(3, 4, with_maps=False, seed=13)
    spy = Spy()
    result = run(RandomizedSmoothing(spy, sigma=0.2, copies=2), batch)
    assert result.attacked.all()
    others = batch.pred_mask.clone()
    others[torch.arange(3), result.adv_index] = False  # scored agents the attack leaves as they are
    seen = [copies_of(call, 2)[0][:, others] for call in spy.calls]
    assert len(seen) == (run.steps + 2) * run.eot  # the input, 3 steps, the last iterate scored
    for i in range(len(seen)):
        for j in range(i):
            assert not torch.allclose(seen[i], seen[j]), f"calls {j} and {i} saw the same noise"


def test_eot_attack_is_stronger_than_plain_pgd_against_randomized_smoothing():
    """Scored on fresh noise, PGD with one noise draw per step (eot 1) gains less than EOT over 8 draws:
    its sign steps follow one draw's gradient, and `iterate=best` keeps the iterate that looked best on
    one draw. Few copies (2) at sigma = 1 m make each call's noise large against the attack's effect, so
    the gap shows on 48 scenes; the undefended model (deterministic) gives both the same result."""
    batch = make_batch(48, 5, with_maps=False, seed=41)
    plain = ConstantVelocity(12, 5)
    model = RandomizedSmoothing(plain, sigma=1.0, copies=2)

    def expected_error(model, batch, draws=64):  # fresh noise: a seed no attack used
        torch.manual_seed(12345)
        with torch.no_grad():
            total = sum(
                l_obj(model(batch).samples, batch.fut, batch.fut_mask, batch.pred_mask) for _ in range(draws)
            )
        return total / draws

    pgd, eot = AdvDO(steps=10, eot=1)(model, batch), AdvDO(steps=10, eot=8)(model, batch)
    attacked = pgd.attacked
    assert attacked.sum() >= 40
    benign = expected_error(model, batch)[attacked]
    pgd_gain = (expected_error(model, pgd.batch)[attacked] - benign).mean()
    eot_gain = (expected_error(model, eot.batch)[attacked] - benign).mean()
    assert pgd_gain > 0 and eot_gain > 1.2 * pgd_gain
    assert torch.equal(
        AdvDO(steps=10, eot=1)(plain, batch).batch.hist, AdvDO(steps=10, eot=8)(plain, batch).batch.hist
    )


def test_attacks_that_freeze_the_noise_are_refused(tmp_path, caplog):
    model = RandomizedSmoothing(ConstantVelocity(), copies=2)
    with pytest.raises(ValueError, match="attack opt_init: fixed_latents=true"):
        check_attacks(model, {"none": object(), "opt_init": AdvDO(fixed_latents=True, eot=4)})
    adaptive = Adaptive({"eot": {"attack": AdvDO(fixed_latents=True, eot=2)}})
    with pytest.raises(ValueError, match="attack adaptive candidate eot/0: fixed_latents=true"):
        check_attacks(model, {"adaptive": adaptive})
    check_attacks(
        TrajectorySmoothing(ConstantVelocity()), {"opt_init": AdvDO(fixed_latents=True)}
    )  # no noise
    with caplog.at_level(logging.WARNING, logger="models.defence"):
        check_attacks(model, {"opt_init": AdvDO()})
    assert "no attack averages over the RandomizedSmoothing noise" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="models.defence"):
        check_attacks(model, {"opt_init": AdvDO(eot=4)})
    assert not caplog.text
    overrides = [
        "attacks=[opt_init]",
        "+attack_overrides.opt_init.fixed_latents=true",
        "defence=randomized_smoothing",
    ]
    with pytest.raises(ValueError, match="fixed_latents=true"):
        evaluate(compose_config("eval", overrides, output_dir=tmp_path))
