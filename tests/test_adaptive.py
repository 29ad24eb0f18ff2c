"""Adaptive evaluation: random starts find what PGD cannot on a gradient-masking model, EOT averages
fresh draws, and the merge keeps each scene's worst candidate."""

import dataclasses

import pytest
import torch
from hydra.utils import instantiate
from torch import nn

from advdo.adaptive import Adaptive, merge
from advdo.advdo import AdvDO
from advdo.losses import l_obj
from advdo.scenes import NoAttack
from models.base import Prediction
from models.constant_velocity import ConstantVelocity
from tests.factories import make_batch
from tests.helpers import compose_config
from tests.test_attacks import Counting, TinyPredictor


class Quantised(nn.Module):
    """Constant velocity on histories rounded to 5 cm: gradients w.r.t. the input are exactly 0 (a
    non-differentiable input stage), while the predictions do depend on the input."""

    default_num_samples = 5

    def __init__(self):
        super().__init__()
        self.inner = ConstantVelocity(12, 5)

    def forward(self, batch, num_samples=None):
        rounded = torch.round(batch.hist * 20) / 20
        return Prediction(samples=self.inner(batch.replace(hist=rounded), num_samples).samples)


def scene_error(model, batch):
    with torch.no_grad():
        return l_obj(model(batch).samples, batch.fut, batch.fut_mask, batch.pred_mask)


def test_gradient_masking_fools_pgd_but_not_the_adaptive_evaluation():
    batch = make_batch(8, 5, with_maps=False, seed=11)
    model = Quantised()
    pgd = AdvDO(steps=10)(model, batch)
    adaptive = Adaptive({"opt_init": {"attack": AdvDO(steps=10, random_start=(1.0, 0.05)), "restarts": 4}})(
        model, batch
    )
    attacked = adaptive.attacked
    assert attacked.sum() >= 4 and torch.equal(attacked, pgd.attacked)
    benign = scene_error(model, batch)[attacked]
    pgd_gain = scene_error(model, pgd.batch)[attacked] - benign  # only l_col / l_bh gradients move it
    gain = scene_error(model, adaptive.batch)[attacked] - benign
    assert (gain >= pgd_gain - 1e-6).all()  # restart 0 is the PGD run itself (a deterministic model)
    assert gain.mean() > 2 * pgd_gain.mean() + 0.1  # the gradient-free random starts find far more
    assert (adaptive.diagnostics["candidate"][attacked] > 0).any()  # won by a random restart


def test_random_start_stays_inside_the_bounds_and_the_tube():
    batch = make_batch(6, 4, with_maps=False, seed=12)
    attack = AdvDO(steps=1, random_start=(1.0, 0.05), iterate="last")
    result = attack(ConstantVelocity(12, 5), batch)
    rows = result.attacked
    controls = result.dense_controls[rows]
    assert torch.equal(attack.bounds.project(controls), controls)
    assert (result.diagnostics["dense_deviation_max"][rows] <= attack.eps + 1e-5).all()
    assert (result.diagnostics["dense_deviation_max"][rows] > 1e-3).all()


def test_eot_averages_fresh_draws_at_every_step():
    batch = make_batch(3, 4, with_maps=False, seed=13)
    counting = Counting(TinyPredictor())
    AdvDO(steps=2, eot=3)(counting, batch)
    # candidate 0 (the input) and iterates 0, 1, 2 (the last one scored only): 4 losses of 3 draws each
    assert len(counting.calls) == 4 * 3
    with pytest.raises(ValueError, match="attack.eot must be >= 1"):
        AdvDO(eot=0)


def test_merge_keeps_each_rows_chosen_candidate():
    batch = make_batch(4, 3, with_maps=False, seed=14)
    model = ConstantVelocity(12, 5)
    a = AdvDO(steps=2)(model, batch)
    b = AdvDO(steps=2, mode="opt_end")(model, batch)
    pick = torch.tensor([0, 1, 1, 0])
    out = merge([a, b], pick)
    for i, source in enumerate((a, b, b, a)):
        assert torch.equal(out.batch.hist[i], source.batch.hist[i])
        assert torch.equal(out.batch.heading[i], source.batch.heading[i])
        assert torch.equal(out.dense_states[i], source.dense_states[i])
        assert out.diagnostics["deviation_max"][i] == source.diagnostics["deviation_max"][i]


class Shift:
    """A stand-in attack: every agent's history of scene b moved by shifts[b] metres along x (the
    larger the shift, the worse constant velocity's prediction of the unchanged future)."""

    def __init__(self, shifts):
        self.shifts = torch.tensor(shifts)

    def __call__(self, predictor, batch):
        base = NoAttack()(predictor, batch)
        moved = batch.hist + torch.stack([self.shifts, torch.zeros_like(self.shifts)], -1)[:, None, None]
        return dataclasses.replace(base, batch=base.batch.replace(hist=moved))


def test_adaptive_picks_the_worst_candidate_per_scene():
    """Each scene's worst candidate is known by construction and differs between scenes (a merge that
    always took candidate 0, or one candidate for all scenes, fails)."""
    batch = make_batch(6, 4, with_maps=False, seed=15)
    model = ConstantVelocity(12, 5)
    shifts = [[0.0, 4.0, 0.0, 2.0, 6.0, 0.5], [3.0, 0.0, 1.0, 8.0, 0.0, 0.0], [1.0, 1.0, 5.0, 0.0, 2.0, 3.0]]
    adaptive = Adaptive({f"c{i}": {"attack": Shift(s)} for i, s in enumerate(shifts)})
    out = adaptive(model, batch)
    attacked = out.attacked
    assert attacked.sum() >= 4
    expected = torch.tensor(shifts).abs().argmax(0)
    assert torch.equal(out.diagnostics["candidate"][attacked], expected[attacked])
    assert len(set(expected[attacked].tolist())) == 3
    chosen = torch.tensor(shifts).T[torch.arange(6), out.diagnostics["candidate"]]
    assert torch.allclose(
        out.batch.hist[attacked] - batch.hist[attacked],
        chosen[attacked].view(-1, 1, 1, 1) * torch.tensor([1.0, 0.0]),
    )


def test_adaptive_runs_get_their_own_seeds_never_the_evaluations():
    adaptive = Adaptive(
        {
            "opt_init": {"attack": AdvDO(steps=3), "restarts": 1},
            "opt_end": {"attack": AdvDO(steps=3, mode="opt_end")},
        }
    )
    assert len({run.seed for _, run in adaptive.runs}) == 2 and all(
        run.seed > 2**20 for _, run in adaptive.runs
    )


def test_random_search_candidate_needs_no_gradient():
    """AdvDO with 0 steps and a random start scores the random start (a point of a random search): on a
    model with zero input gradients it still finds the gain that 10 PGD steps from the original miss."""
    batch = make_batch(8, 5, with_maps=False, seed=11)
    model = Quantised()
    assert torch.equal(AdvDO(steps=0)(model, batch).batch.hist, batch.hist)  # no random start: the input
    search = Adaptive({"random_search": {"attack": AdvDO(steps=0, random_start=(1.0, 0.05)), "restarts": 9}})
    out = search(model, batch)
    pgd = AdvDO(steps=10)(model, batch)
    attacked = out.attacked
    benign = scene_error(model, batch)[attacked]
    gain = scene_error(model, out.batch)[attacked] - benign
    pgd_gain = scene_error(model, pgd.batch)[attacked] - benign
    assert (out.diagnostics["candidate"][attacked] > 0).any()  # a random point beat the input
    assert gain.mean() > pgd_gain.mean() + 0.1


def test_adaptive_config_builds_the_documented_candidates():
    cfg = compose_config("eval", ["attack=adaptive"])
    adaptive = instantiate(cfg.attack, _convert_="all")
    modes = [(run.mode, run.steps, run.random_start is not None, run.eot) for _, run in adaptive.runs]
    assert modes.count(("opt_init", 100, True, 1)) == 3 and modes.count(("opt_end", 100, True, 1)) == 3
    assert ("opt_init", 100, False, 4) in modes
    assert modes.count(("opt_init", 0, True, 1)) == 8 and len(modes) == 18  # the random search
    cfg = compose_config("eval", ["attack=adaptive", "attack.steps=30"])
    steps = [run.steps for _, run in instantiate(cfg.attack, _convert_="all").runs]
    assert steps.count(30) == 9 and steps.count(0) == 9  # the random search stays gradient-free
    with pytest.raises(ValueError, match="needs attack.random_start"):
        Adaptive({"x": {"attack": AdvDO(), "restarts": 2}})
