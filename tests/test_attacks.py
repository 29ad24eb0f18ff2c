import math

import pytest
import torch
from torch import nn

from advdo.advdo import AdvDO
from advdo.bounds import DatasetBounds, PhysicalBounds, physical_violated
from advdo.dynamics import wrap_angle
from advdo.losses import l_col
from advdo.reconstruct import reconstruct
from advdo.scenes import NoAttack, select_adversary
from advdo.search import Search
from data.batch import VEHICLE, SceneBatch
from models.base import Prediction, Predictor, agent_frame, from_agent_frame, to_agent_frame
from models.constant_velocity import ConstantVelocity
from tests.factories import make_batch


class TinyPredictor(Predictor):
    """Trainable victim: MLP on each agent's history in its own frame, with dropout and sampled noise."""

    def __init__(self, hist_len=4, fut_len=12, num_samples=5):
        super().__init__()
        self.fut_len, self.default_num_samples = fut_len, num_samples
        self.net = nn.Sequential(
            nn.Linear(3 * hist_len + 4, 32), nn.Tanh(), nn.Dropout(0.2), nn.Linear(32, 2 * fut_len)
        )

    def forward(self, batch, num_samples=None):
        k = num_samples or self.default_num_samples
        frame = agent_frame(batch)
        hist = to_agent_frame(batch.hist, *frame)  # [B, N, H, 2]
        rel = batch.heading - batch.heading[:, :, -1:]
        feats = torch.cat([hist.flatten(2), rel, torch.randn(*hist.shape[:2], 4)], -1)
        b, n = hist.shape[:2]
        out = []
        for _ in range(k):
            feats = torch.cat([feats[..., :-4], torch.randn(b, n, 4)], -1)
            out.append(self.net(feats).view(b, n, self.fut_len, 2))
        samples = from_agent_frame(torch.stack(out, 2), *frame)
        return Prediction(samples=samples)


class Counting(nn.Module):
    """Wraps a predictor and records the batch size of every forward."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.calls = inner, []
        self.default_num_samples = inner.default_num_samples

    def forward(self, batch, num_samples=None):
        self.calls.append((batch.batch_size, batch.hist_len))
        return self.inner(batch, num_samples)


ATTACKS = [
    lambda **kw: AdvDO(mode="opt_init", **kw),
    lambda **kw: AdvDO(mode="opt_end", **kw),
    lambda **kw: Search(bounds="physical", **kw),
]


def clone(batch):
    return {k: v.clone() for k, v in vars(batch).items() if isinstance(v, torch.Tensor)}


@pytest.mark.parametrize("make", ATTACKS)
def test_zero_steps_is_exactly_benign(make):
    batch = make_batch(4, 5, with_maps=False)
    result = make(steps=0)(TinyPredictor(), batch)
    assert result.attacked.all()
    assert torch.equal(result.batch.hist, batch.hist) and torch.equal(result.batch.heading, batch.heading)


@pytest.mark.parametrize("make", ATTACKS)
def test_hygiene(make):
    batch = make_batch(4, 5, with_maps=False)
    before = clone(batch)
    model = TinyPredictor()
    model.train()
    model.net[0].eval()  # a mixed mode must come back as it was
    for p in model.parameters():
        p.grad = torch.full_like(p, 0.5)
    model.net[3].bias.requires_grad_(False)  # flags differ per parameter and must come back
    flags = [p.requires_grad for p in model.parameters()]
    modes = [m.training for m in model.modules()]
    rng = torch.get_rng_state()
    result = make(steps=3)(model, batch)
    assert torch.equal(torch.get_rng_state(), rng)
    assert [m.training for m in model.modules()] == modes
    assert [p.requires_grad for p in model.parameters()] == flags
    assert all(torch.equal(p.grad, torch.full_like(p, 0.5)) for p in model.parameters())
    for k, v in clone(batch).items():
        assert torch.equal(v, before[k]), k
    assert torch.isfinite(result.batch.hist).all()


def test_one_batched_forward_per_step():
    batch = make_batch(6, 5, with_maps=False)
    model = Counting(TinyPredictor())
    AdvDO(steps=4)(model, batch)
    assert model.calls == [(6, 4)] * (4 + 2)  # benign + 4 gradient steps + the final iterate
    model.calls.clear()
    Search(bounds="physical", steps=4)(model, batch)
    assert model.calls == [(6, 4)] * (4 + 1)


def test_last_iterate_scores_only_the_gradient_steps():
    batch = make_batch(6, 5, with_maps=False)
    model = Counting(TinyPredictor())
    AdvDO(steps=4, iterate="last")(model, batch)
    assert model.calls == [(6, 4)] * 4
    model.calls.clear()
    Search(bounds="physical", steps=4, iterate="last")(model, batch)
    assert model.calls == [(6, 4)] * 4


@pytest.mark.parametrize("mode", ["opt_init", "opt_end"])
def test_last_iterate_is_the_final_pgd_iterate(mode):
    """`last` returns iterate K itself: K sign steps from the best attack's path at K - 1 steps."""
    batch = make_batch(5, 5, with_maps=False, seed=3)
    model = ConstantVelocity(12, 5)
    last = AdvDO(mode=mode, steps=4, iterate="last")(model, batch)
    assert (last.diagnostics["best_step"][last.attacked] == 5).all()  # 0: input, 1 + i: after i steps
    f = 5
    rows = torch.arange(5)[last.attacked]
    adv = last.adv_index[last.attacked]
    assert torch.allclose(last.batch.hist[rows, adv], last.dense_states[last.attacked, ::f, :2])
    controls = last.dense_controls[last.attacked]
    bounds = AdvDO().bounds
    assert torch.equal(bounds.project(controls), controls)
    moved = (last.batch.hist[rows, adv] - batch.hist[rows, adv]).norm(dim=-1).amax(-1)
    assert (moved > 1e-3).all()
    assert {"objective_first", "objective_last_scored"} <= last.diagnostics.keys()
    assert "objective_benign" not in last.diagnostics


def test_last_iterate_follows_the_same_path_as_best():
    """With one step both variants take the same sign step; `best` keeps it only where it helps."""
    batch = make_batch(5, 5, with_maps=False, seed=4)
    model = ConstantVelocity(12, 5)
    last = AdvDO(steps=1, iterate="last")(model, batch)
    best = AdvDO(steps=1, iterate="best")(model, batch)
    kept = best.diagnostics["best_step"] == 2  # the iterate after one sign step
    assert kept.any()
    assert torch.allclose(best.batch.hist[kept], last.batch.hist[kept])


@pytest.mark.parametrize("make", ATTACKS)
def test_batched_equals_per_scene(make):
    batch = make_batch(4, 5, with_maps=False, seed=2)
    attack = make(steps=5)
    full = attack(ConstantVelocity(12, 5), batch)
    for b in range(4):
        one = attack(ConstantVelocity(12, 5), batch.index(slice(b, b + 1)))
        assert torch.allclose(one.batch.hist, full.batch.hist[b : b + 1], atol=1e-4)
        assert torch.equal(one.adv_index, full.adv_index[b : b + 1])


def test_inference_mode_gives_clear_error():
    with torch.inference_mode(), pytest.raises(RuntimeError, match="inference_mode=False"):
        AdvDO(steps=1)(TinyPredictor(), make_batch(2, 3, with_maps=False))


def test_adversarial_history_is_the_original_plus_the_rollout_change():
    batch = make_batch(5, 5, with_maps=False)
    result = AdvDO(mode="opt_init", steps=5)(ConstantVelocity(12, 5), batch)
    rows = torch.arange(5)
    changed = result.diagnostics["best_step"] > 0
    assert changed.any()
    adv = result.adv_index.clamp(min=0)
    hist, heading = batch.hist[rows, adv][changed], batch.heading[rows, adv][changed]
    recon = reconstruct(hist, batch.hist_mask[rows, adv][changed], batch.dt, heading=heading)
    change = result.dense_states[changed, ::5] - recon.states[:, ::5]
    assert torch.allclose(result.batch.hist[rows, adv][changed], hist + change[..., :2], atol=1e-4)
    assert torch.allclose(result.batch.heading[rows, adv][changed], heading + change[..., 2], atol=1e-4)
    others = torch.ones_like(batch.agent_mask)
    others[rows, adv] = False
    assert torch.equal(result.batch.hist[others], batch.hist[others])
    dense = result.dense_states
    lo, hi = PhysicalBounds().lower(dense), PhysicalBounds().upper(dense)
    assert (result.dense_controls >= lo - 1e-6).all() and (result.dense_controls <= hi + 1e-6).all()


def test_attack_strength_order_on_constant_velocity():
    batch = make_batch(16, 5, with_maps=False, seed=3)
    model = ConstantVelocity(12, 5)
    init = AdvDO(mode="opt_init")(model, batch).diagnostics
    end = AdvDO(mode="opt_end")(model, batch).diagnostics
    benign = init["objective_benign"].mean()
    assert init["objective"].mean() > 1.3 * benign
    assert end["objective"].mean() <= init["objective"].mean()


def hand_scene(positions, scored, speeds):
    """One scene, agents at `positions` driving along +x at `speeds` (4 x 0.5 s history)."""
    n = len(positions)
    t = torch.arange(16).float() * 0.5
    start = torch.tensor(positions, dtype=torch.float)
    v = torch.tensor(speeds, dtype=torch.float)
    track = start[:, None] + torch.stack([v[:, None] * t, torch.zeros(n, 16)], -1)
    ones = torch.ones(1, n, dtype=torch.bool)
    return SceneBatch(
        hist=track[None, :, :4],
        hist_mask=torch.ones(1, n, 4, dtype=torch.bool),
        fut=track[None, :, 4:],
        fut_mask=torch.ones(1, n, 12, dtype=torch.bool),
        agent_mask=ones,
        pred_mask=torch.tensor([scored]),
        heading=torch.zeros(1, n, 4),
        agent_type=torch.full((1, n), VEHICLE),
        origin=torch.zeros(1, 2),
        dt=0.5,
    )


def test_agent_choice_and_skips():
    scene = hand_scene([[0, 0], [50, 0], [52, 3], [100, 0]], [True, True, True, True], [5, 5, 0.2, 5])
    _, adv, _ = select_adversary(scene, "closest")
    assert adv.tolist() == [1]  # agent 2 is nearer but stands still
    _, adv, _ = select_adversary(scene, "first")
    assert adv.tolist() == [0]
    scenes, adv, _ = select_adversary(scene, "each")
    assert adv.tolist() == [0, 1, 3] and scenes.tolist() == [0, 0, 0]
    r1, r2 = (select_adversary(scene, "random", seed=s)[1] for s in (0, 0))
    assert torch.equal(r1, r2) and r1.item() in (0, 1, 3)
    lonely = hand_scene([[0, 0], [9, 9]], [True, False], [5, 5])
    still = hand_scene([[0, 0], [9, 9]], [True, True], [0.1, 0.2])
    for bad, reason in ((lonely, "too_few_scored"), (still, "no_eligible_agent")):
        for attack in (AdvDO(steps=2), Search(bounds="physical", steps=2), NoAttack()):
            result = attack(ConstantVelocity(12, 5), bad)
            assert not result.attacked.any() and result.adv_index.tolist() == [-1]
            assert result.skipped[reason] == 1
            assert torch.equal(result.batch.hist, bad.hist)
    each = AdvDO(steps=2, agent="each")(ConstantVelocity(12, 5), scene)
    assert each.batch.batch_size == 3 and each.adv_index.tolist() == [0, 1, 3]


def test_collision_term_pushes_away():
    other = torch.zeros(1, 2, 4, 2)
    other[:, 1] = torch.tensor([5.0, 0.0])
    valid = torch.tensor([[[False] * 4, [True] * 4]])
    adv = torch.zeros(1, 4, 2, requires_grad=True)
    (grad,) = torch.autograd.grad(l_col(adv, other, valid).sum(), adv)
    # descending the loss moves the agent in -x, away from the other agent at +5 m
    assert (-grad[..., 0] < 0).all()


def long_batch(batch_size, hist_len, fut_len, seed=0):
    return make_batch(batch_size, 4, hist_len, fut_len, with_maps=False, seed=seed)


def test_consecutive_frames():
    lp, h = 6, 4
    batch = long_batch(3, h + lp - 1, 12)
    model = Counting(ConstantVelocity(12, 5))
    result = AdvDO(mode="opt_init", steps=3, num_frames=lp)(model, batch)
    assert set(model.calls) == {(3 * lp, h)}
    assert result.batch.hist_len == h + lp - 1
    assert result.dense_states.shape[1] == (h + lp - 2) * 5 + 1
    zero = AdvDO(steps=0, num_frames=lp)(model, batch)
    assert torch.equal(zero.batch.hist, batch.hist)
    with pytest.raises(ValueError, match="num_frames"):
        AdvDO(mode="opt_end", num_frames=lp)


def test_search_stats_bounds_hold_and_cache(tmp_path):
    g = torch.Generator().manual_seed(0)
    train = []
    for seed in range(3):  # tracks with annotation noise, like real labels
        b = make_batch(8, 5, with_maps=False, seed=seed)
        noisy = b.replace(
            hist=b.hist + 0.1 * torch.randn(b.hist.shape, generator=g),
            fut=b.fut + 0.1 * torch.randn(b.fut.shape, generator=g),
        )
        train.append(noisy)
    stats = DatasetBounds.load_or_compute(tmp_path / "stats.json", lambda: iter(train), source="toy")
    assert stats.num_tracks > 0 and stats.speed > 3
    assert DatasetBounds.load(tmp_path / "stats.json") == stats
    batch = make_batch(6, 5, with_maps=False, seed=7)
    for bounds, attack in (
        (stats, Search(bounds="stats", stats=str(tmp_path / "stats.json"))),
        (None, Search(bounds="physical")),
    ):
        result = attack(ConstantVelocity(12, 5), batch)
        rows = torch.arange(6)
        adv = result.adv_index.clamp(min=0)
        track = torch.cat([result.batch.hist[rows, adv], batch.fut[rows, adv]], 1)
        mask = torch.ones(track.shape[:2], dtype=torch.bool)
        ok = ~result.diagnostics["original_infeasible"]
        bad = (
            bounds.violated(track, mask, 0.5)
            if bounds
            else physical_violated(track, mask, 0.5, PhysicalBounds())
        )
        assert not bad[ok].any()
        offset = (result.batch.hist[rows, adv] - batch.hist[rows, adv]).norm(dim=-1)
        assert offset.max() <= 1.0 + 1e-5
        assert (result.diagnostics["best_step"] > 0).any()
    with pytest.raises(ValueError, match="attack.stats"):
        Search(bounds="stats")


def edge_case_batch(num_scenes=260, seed=0):
    """Scenes of 4 agents each with edge-case histories (>= 1,000 histories in all)."""
    g = torch.Generator().manual_seed(seed)
    n, h, t, dt = 4, 4, 12, 0.5
    steps = h + t
    kind = torch.randint(0, 6, (num_scenes, n), generator=g)
    time = torch.arange(steps).float() * dt
    heading0 = torch.rand(num_scenes, n, 1, generator=g) * 2 * math.pi - math.pi
    speed = 2 + 10 * torch.rand(num_scenes, n, 1, generator=g)
    speed = torch.where(kind[..., None] == 0, torch.zeros_like(speed), speed)  # stationary
    speed = torch.where(kind[..., None] == 4, 30 + 20 * torch.rand_like(speed), speed)  # very fast
    turn = torch.where(kind[..., None] == 2, torch.full_like(speed, 0.9), torch.zeros_like(speed))  # sharp
    heading = heading0 + turn * time
    sign = torch.where((kind[..., None] == 1) & (time > 1.0), -1.0, 1.0)  # reversing
    vel = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * (speed * sign)[..., None] * dt
    noise = torch.randn(num_scenes, n, steps, 2, generator=g) * 0.05
    start = torch.randn(num_scenes, n, 1, 2, generator=g) * 20
    far = (kind == 5)[..., None, None]
    start = torch.where(far, start + 2e4, start)  # coordinates far from the origin
    pos = start + torch.cumsum(vel, 2) - vel[:, :, :1] + noise
    hist_mask = torch.ones(num_scenes, n, h, dtype=torch.bool)
    missing = torch.rand(num_scenes, n, h, generator=g) < 0.15
    missing[..., -1] = False
    hist_mask &= ~missing
    return SceneBatch(
        hist=pos[:, :, :h].contiguous(),
        hist_mask=hist_mask,
        fut=pos[:, :, h:].contiguous(),
        fut_mask=torch.ones(num_scenes, n, t, dtype=torch.bool),
        agent_mask=torch.ones(num_scenes, n, dtype=torch.bool),
        pred_mask=torch.ones(num_scenes, n, dtype=torch.bool),
        heading=wrap_angle(heading[:, :, :h]),
        agent_type=torch.full((num_scenes, n), VEHICLE),
        origin=torch.zeros(num_scenes, 2),
        dt=dt,
    )


def test_fuzz_edge_cases():
    batch = edge_case_batch()
    assert batch.batch_size * batch.num_agents >= 1000
    bounds = PhysicalBounds()
    for model in (ConstantVelocity(12, 5), TinyPredictor()):
        for mode in ("opt_init", "opt_end"):
            result = AdvDO(mode=mode, steps=4, agent="each")(model, batch)
            assert result.attacked.sum() > 100
            assert torch.isfinite(result.batch.hist).all() and torch.isfinite(result.batch.heading).all()
            assert torch.isfinite(result.dense_states).all()
            for v in result.diagnostics.values():
                assert torch.isfinite(v.float()).all()
            c = result.dense_controls[result.attacked]
            assert (c >= bounds.lower(c) - 1e-6).all() and (c <= bounds.upper(c) + 1e-6).all()
        search = Search(bounds="physical", steps=3)(model, batch)
        assert torch.isfinite(search.batch.hist).all() and torch.isfinite(search.batch.heading).all()


def test_search_with_fixed_current_keeps_the_current_state():
    batch = make_batch(5, 5, with_maps=False, seed=6)
    result = Search(bounds="physical", steps=5, fixed_current=True)(ConstantVelocity(12, 5), batch)
    rows = torch.arange(5)
    adv = result.adv_index.clamp(min=0)
    changed = result.diagnostics["best_step"] > 0
    assert changed.any()
    new, old = result.batch.hist[rows, adv], batch.hist[rows, adv]
    assert torch.equal(new[:, -1], old[:, -1])
    assert torch.equal(result.batch.heading[rows, adv, -1], batch.heading[rows, adv, -1])
    assert (new[changed, :-1] != old[changed, :-1]).any()
