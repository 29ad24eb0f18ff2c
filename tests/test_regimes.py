"""Training regimes: no attack gradient reaches the optimiser, modes restored, data order independent of
the regime, augmentation moves histories along the drawn direction, adversarial validation metrics."""

import json
import math

import lightning as L
import pytest
import torch
from torch import nn

from advdo.advdo import AdvDO
from advdo.augment import DirectionalAugment
from advdo.scenes import NoAttack
from advdo.search import Search
from data.batch import PEDESTRIAN
from data.datamodule import datamodule_from_config
from models.base import Prediction, Predictor, agent_frame, from_agent_frame, to_agent_frame
from models.lstm import LSTMPredictor
from tests.factories import make_batch
from tests.helpers import compose_config
from train import build_module, train
from trainers.metrics import TrajectoryMetrics
from trainers.module import TrajectoryModule
from trainers.regimes import Adversarial, Augment, Benign, build_regime, derive_seed, stats_path

TINY = ["data.num_train=24", "data.num_val=8", "data.num_test=8", "data.batch_size=8", "logger=none"]
CHEAP = ["regime.attack_steps=2", "regime.val_attack_steps=1", "robustness.attacks=[]"]


class Deterministic(Predictor):
    """A noise-free trainable predictor with dropout (so eval/train mode matters for the attack)."""

    def __init__(self, hist_len=4, fut_len=12, num_samples=5):
        super().__init__()
        self.fut_len, self.default_num_samples = fut_len, num_samples
        self.net = nn.Sequential(nn.Linear(2 * hist_len, 16), nn.Tanh(), nn.Dropout(0.3))
        self.head = nn.Linear(16, 2 * fut_len * num_samples)

    def forward(self, batch, num_samples=None):
        k = num_samples or self.default_num_samples
        frame = agent_frame(batch)
        h = self.net(to_agent_frame(batch.hist, *frame).flatten(2))
        out = self.head(h).view(*h.shape[:2], -1, self.fut_len, 2)[:, :, :k]
        return Prediction(samples=from_agent_frame(out, *frame))

    def loss(self, batch):
        eval_mode = [m for m in self.modules() if not m.training]
        torch.manual_seed(0)  # dropout identical in every call: losses comparable across regimes
        samples = self(batch).samples
        err = ((samples - batch.fut[:, :, None]) ** 2).sum(-1).mean(-1).amin(-1)  # [B, N]
        loss = (err * batch.pred_mask).sum() / batch.pred_mask.sum()
        return {"loss": loss, "eval_modules": torch.tensor(float(len(eval_mode)))}


def module_with(regime, predictor):
    return TrajectoryModule(predictor, num_samples=5, regime=regime)


def grads(module):
    return [None if p.grad is None else p.grad.clone() for p in module.parameters()]


@pytest.mark.parametrize("clean_weight", [0.0, 0.5])
def test_zero_attack_steps_equals_benign(clean_weight):
    batch = make_batch(4, 5)
    torch.manual_seed(1)
    benign = module_with(Benign(), LSTMPredictor(hidden=16, latent=4))
    adversarial = module_with(
        Adversarial(AdvDO(), attack_steps=0, clean_weight=clean_weight), LSTMPredictor(hidden=16, latent=4)
    )
    adversarial.load_state_dict(benign.state_dict())
    with pytest.warns(UserWarning, match="self.log"):
        loss_b = benign.training_step(batch, 3)
        loss_a = adversarial.training_step(batch, 3)
    loss_b.backward()
    loss_a.backward()
    if clean_weight == 0.0:  # the same random draws; with the mix the clean loss draws later numbers
        assert torch.equal(loss_a, loss_b)
        for ga, gb in zip(grads(adversarial), grads(benign), strict=True):
            assert (ga is None and gb is None) or torch.equal(ga, gb)
    else:
        assert torch.isfinite(loss_a)


def test_attack_leaves_grads_modes_and_rng_untouched():
    predictor = Deterministic()
    predictor.train()
    predictor.net[2].eval()  # a mixed-mode model: every module's own mode must come back
    for p in predictor.parameters():
        p.grad = torch.full_like(p, 0.5)  # grads accumulated by an earlier micro-batch
    before = [p.grad.clone() for p in predictor.parameters()]
    regime = Adversarial(AdvDO(), attack_steps=3)
    batch = make_batch(4, 5)
    rng = torch.get_rng_state()
    regime.attack(predictor, batch)
    assert torch.equal(torch.get_rng_state(), rng)
    losses, info = regime.losses(predictor, batch, (0, 0, 0))
    assert info["attacked_batch"] == 1.0 and info["objective_gain"] > 0  # the attack did something
    for p, g in zip(predictor.parameters(), before, strict=True):
        assert torch.equal(p.grad, g) and p.requires_grad
    assert predictor.training and not predictor.net[2].training
    assert losses["eval_modules"] == 1  # the training loss ran in the caller's (train) modes
    assert losses["loss"].requires_grad
    benign_loss = predictor.loss(batch)["loss"]
    assert losses["loss"] > benign_loss  # trained on the harder, attacked batch


def test_clean_weight_and_adv_fraction():
    predictor = Deterministic()
    batch = make_batch(4, 5)
    adv = Adversarial(AdvDO(), attack_steps=3).losses(predictor, batch, (0, 0, 0))[0]["loss"]
    clean = predictor.loss(batch)["loss"]
    mixed = Adversarial(AdvDO(), attack_steps=3, clean_weight=0.25).losses(predictor, batch, (0, 0, 0))[0]
    assert mixed["loss"].item() == pytest.approx(0.75 * adv.item() + 0.25 * clean.item(), rel=1e-6)
    never = Adversarial(AdvDO(), attack_steps=3, adv_fraction=0.0)
    losses, info = never.losses(predictor, batch, (0, 0, 0))
    assert info == {"attacked_batch": 0.0} and torch.equal(losses["loss"], clean)
    half = Adversarial(AdvDO(), adv_fraction=0.3, seed=7)
    picks = [[half.attacks_batch((e, i, 0)) for i in range(100)] for e in range(4)]
    assert picks == [[half.attacks_batch((e, i, 0)) for i in range(100)] for e in range(4)]
    for epoch in picks:  # stratified: any n consecutive batches hold floor(0.3 n) or ceil(0.3 n) attacked
        for n in (1, 3, 7, 10, 33):
            for start in range(0, 100 - n):
                assert math.floor(0.3 * n) <= sum(epoch[start : start + n]) <= math.ceil(0.3 * n)
    assert len({tuple(epoch) for epoch in picks}) > 1  # each epoch has its own offset
    assert [half.attacks_batch((0, i, 1)) for i in range(100)] == picks[0]  # the same on every rank
    other_seed = Adversarial(AdvDO(), adv_fraction=0.3, seed=8)
    assert any([other_seed.attacks_batch((e, i, 0)) for i in range(100)] != picks[e] for e in range(4))
    rng = torch.get_rng_state()
    half.attacks_batch((0, 1, 0))
    assert torch.equal(torch.get_rng_state(), rng)
    assert derive_seed(0, 1, 2) != derive_seed(0, 2, 1)


def test_val_attack_steps_apply_to_attacks_with_steps_only():
    attack = AdvDO(steps=30)
    regime = Benign(val_attacks={"none": NoAttack(), "advdo_opt_init": attack}, val_attack_steps=2)
    assert regime.val_attacks["advdo_opt_init"].steps == 2 and attack.steps == 30  # a copy
    assert isinstance(regime.val_attacks["none"], NoAttack)
    assert regime.attacks_val_batch(0) and not Benign().attacks_val_batch(0)
    assert not Benign(val_attacks={"a": attack}, val_batches=1).attacks_val_batch(1)


def test_training_attack_returns_the_last_iterate_unless_told():
    attack = AdvDO(steps=30)
    regime = Adversarial(attack, attack_steps=3)
    assert regime.attack.iterate == "last" and attack.iterate == "best"  # a copy
    assert Adversarial(attack, attack_iterate=None).attack.iterate == "best"
    assert Adversarial(Search(bounds="physical"), attack_iterate="best").attack.iterate == "best"
    predictor = Deterministic()
    result = regime.attack(predictor, make_batch(4, 5))
    assert (result.diagnostics["best_step"][result.attacked] == 4).all()


def test_regime_errors():
    with pytest.raises(ValueError, match="regime.attack_iterate"):
        Adversarial(AdvDO(), attack_iterate="first")
    with pytest.raises(ValueError, match="regime.attack_iterate=last.*no iterate option"):
        Adversarial(NoAttack())
    with pytest.raises(ValueError, match="regime.clean_weight"):
        Adversarial(AdvDO(), clean_weight=2.0)
    with pytest.raises(ValueError, match="regime.attack_steps"):
        Adversarial(AdvDO(), attack_steps=-1)
    with pytest.raises(ValueError, match="regime.aug_prob"):
        Augment(DirectionalAugment(), aug_prob=1.5)
    cfg = compose_config("train", ["regime=benign", "regime.val_attacks=[nope]"])
    with pytest.raises(ValueError, match="unknown attack 'nope'.*regime.val_attacks"):
        build_regime(cfg, None)


class _Recorder(L.Callback):
    """Training batches seen (scene names) and the parameter grads right before each backward."""

    def __init__(self):
        self.order, self.problems, self.snapshot = [], [], None

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.order.append(tuple(batch.scene_name))

    def on_before_backward(self, trainer, module, loss):
        for i, p in enumerate(module.parameters()):
            expected = None if self.snapshot is None else self.snapshot[i]
            same = (p.grad is None and expected is None) or (
                p.grad is not None and expected is not None and torch.equal(p.grad, expected)
            )
            if not same and p.grad is not None and self.snapshot is None:
                same = not bool(p.grad.any())  # zeroed instead of set to None
            if not same:
                self.problems.append((trainer.global_step, i))

    def on_after_backward(self, trainer, module):
        self.snapshot = [None if p.grad is None else p.grad.clone() for p in module.parameters()]

    def on_before_zero_grad(self, trainer, module, optimizer):
        self.snapshot = None


def _fit(overrides, tmp_path, epochs=2, **trainer_kwargs):
    cfg = compose_config("train", ["data.num_train=32", *TINY[1:], *overrides], output_dir=tmp_path)
    L.seed_everything(0)
    dm = datamodule_from_config(cfg.data, cfg.paths.cache_dir)
    module = build_module(cfg, dm)
    recorder = _Recorder()
    trainer = L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        inference_mode=False,
        num_sanity_val_steps=0,
        callbacks=[recorder],
        **trainer_kwargs,
    )
    trainer.fit(module, datamodule=dm)
    return recorder, trainer, module


def test_data_order_and_no_gradient_leak_under_accumulation_and_amp(tmp_path):
    lstm = [
        "model.hidden=16",
        "model.latent=4",
        "regime.val_attacks=[advdo_opt_init]",
        "regime.val_batches=1",
    ]
    benign, _, _ = _fit(["regime=benign", *lstm], tmp_path / "b")
    adversarial, trainer, _ = _fit(
        [
            "regime=adversarial",
            "regime.attack_steps=2",
            "regime.clean_weight=0.5",
            "regime.adv_fraction=0.5",
            *lstm,
        ],
        tmp_path / "a",
        accumulate_grad_batches=2,
        precision="bf16-mixed",
    )
    augment, _, _ = _fit(["regime=augment", "regime.augmenter.steps=2", *lstm], tmp_path / "g")
    assert len(benign.order) == 8 and len(set(benign.order[:4])) == 4
    assert benign.order[:4] != benign.order[4:]  # shuffled per epoch ...
    assert adversarial.order == benign.order == augment.order  # ... identically in every regime
    assert not adversarial.problems, "the attack changed parameter grads before the training backward"
    assert not benign.problems
    assert "train_adversarial/attacked_batch" in trainer.callback_metrics
    assert "val_adv/advdo_opt_init/minADE_5" in trainer.callback_metrics


def test_adversarial_run_logs_val_and_test_attack_metrics(tmp_path):
    overrides = ["regime=adversarial", *CHEAP, "logger=tensorboard", "trainer.max_epochs=1"]
    cfg = compose_config("train", [*TINY[:-1], *overrides], output_dir=tmp_path)
    metrics, objs = train(cfg)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved == pytest.approx(metrics)
    for stage in ("val", "test"):
        assert f"{stage}/minADE_5" in saved
        for attack in ("advdo_opt_init", "search"):
            for key in ("minADE_5", "minFDE_5", "MR_5", "ORR_5", "attacked", "deviation_mean"):
                assert f"{stage}_adv/{attack}/{key}" in saved, (stage, attack, key)
            assert saved[f"{stage}_adv/{attack}/violation_rate_clean"] >= 0
        assert (
            saved[f"{stage}_adv/advdo_opt_init/objective"]
            >= saved[f"{stage}_adv/advdo_opt_init/objective_benign"]
        )
    # the search attack's bounds come from the training split, cached once
    assert stats_path(cfg.data, cfg.paths.cache_dir).is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for events in (tmp_path / "tensorboard").glob("events.out.tfevents.*"):
        acc = EventAccumulator(str(events), size_guidance={"images": 0})
        acc.Reload()
        tags |= set(acc.Tags()["images"])
    assert {"val/scenes", "val_adv/advdo_opt_init/scenes", "val_adv/search/scenes"} <= tags
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    assert ckpt["hyper_parameters"]["regime_name"] == "adversarial"
    assert all(k.startswith("predictor.") for k in ckpt["state_dict"])


def test_experiments_select_regime_and_attack():
    expected = {
        "benign": ("Benign", None),
        "rob_search": ("Adversarial", "Search"),
        "rob_ours": ("Adversarial", "AdvDO"),
        "aug_advdo": ("Augment", None),
    }
    for name, (regime, attack) in expected.items():
        for extra in ([], ["model=agentformer_small", "data=nuscenes"]):
            cfg = compose_config("train", [f"experiment={name}", *extra])
            assert cfg.regime._target_.endswith(regime), name
            if attack:
                assert cfg.attack._target_.endswith(attack), name
            if extra:
                assert cfg.data.name == "nuscenes" and cfg.model.d_model == 64


# ---- augmentation ----


def test_augment_moves_histories_along_directions_only_where_drawn():
    batch = make_batch(6, 5)
    types = batch.agent_type.clone()
    types[:, 1] = PEDESTRIAN
    hist_mask = batch.hist_mask.clone()
    hist_mask[:, 2, 0] = False
    batch = batch.replace(agent_type=types, hist_mask=hist_mask)
    aug = DirectionalAugment(steps=10)
    out = aug(batch, 1.0, torch.Generator().manual_seed(0))
    eligible = aug.eligible(batch)
    assert torch.equal(out.augmented, eligible) and not eligible[:, 1:3].any()
    untouched = ~out.augmented
    assert torch.equal(out.batch.hist[untouched], batch.hist[untouched])
    assert torch.equal(out.batch.heading[untouched], batch.heading[untouched])
    disp = (out.batch.hist - batch.hist)[out.augmented]  # [M, H, 2]
    d = out.direction[out.augmented]
    along = (disp * d[:, None]).sum(-1).mean(-1)
    across = (disp[..., 0] * d[:, None, 1] - disp[..., 1] * d[:, None, 0]).mean(-1).abs()
    assert (along > 0.2).all() and along.mean() > 2 * across.mean()
    # opt_end: the current position stays, so the history still leads into the true future
    assert (disp[:, -1].norm(dim=-1) < 1e-3).all()
    # the four directions relative to the heading
    cos = (
        d * torch.stack([batch.heading[..., -1].cos(), batch.heading[..., -1].sin()], -1)[out.augmented]
    ).sum(-1)
    assert {round(v) for v in cos.tolist()} == {-1, 0, 1}
    none = aug(batch, 0.0, torch.Generator().manual_seed(0))
    assert not none.augmented.any() and torch.equal(none.batch.hist, batch.hist)
    assert torch.equal(batch.hist, make_batch(6, 5).hist)  # input untouched


def test_augment_batched_equals_per_agent_and_collision_term_resists():
    batch = make_batch(3, 4)
    aug = DirectionalAugment(steps=6)
    hist, mask, heading = batch.hist[:, 0], batch.hist_mask[:, 0], batch.heading[:, 0]
    d = torch.stack([-heading[:, -1].sin(), heading[:, -1].cos()], -1)  # left
    others, valid = batch.hist, batch.hist_mask & (torch.arange(4) > 0)[None, :, None]
    together, _ = aug.optimise(hist, mask, heading, d, others, valid, batch.dt)
    for b in range(3):
        alone, _ = aug.optimise(
            hist[b : b + 1],
            mask[b : b + 1],
            heading[b : b + 1],
            d[b : b + 1],
            others[b : b + 1],
            valid[b : b + 1],
            batch.dt,
        )
        assert torch.allclose(together[b], alone[0], atol=1e-4)
    # a neighbour 2.5 m to the left: a strong collision term keeps the agent further from it
    t = torch.arange(4.0)
    me = torch.stack([5 * t * 0.5, torch.zeros(4)], -1)[None]  # 5 m/s along +x
    other = (me + torch.tensor([0.0, 2.5]))[:, None]
    left = torch.tensor([[0.0, 1.0]])
    ok = torch.ones(1, 1, 4, dtype=torch.bool)
    args = (me, torch.ones(1, 4, dtype=torch.bool), torch.zeros(1, 4), left, other, ok, 0.5)
    free, _ = DirectionalAugment(steps=10, gamma=0.0).optimise(*args)
    held, _ = DirectionalAugment(steps=10, gamma=20.0).optimise(*args)
    assert free[0, :, 1].mean() > held[0, :, 1].mean()


def test_search_bounds_come_from_train_split_without_touching_rng(tmp_path):
    cfg = compose_config(
        "train",
        [*TINY, "regime=adversarial", "attack=search", "regime.val_attacks=[search]"],
        output_dir=tmp_path,
    )
    dm = datamodule_from_config(cfg.data, cfg.paths.cache_dir)
    rng = torch.get_rng_state()
    regime = build_regime(cfg, dm)
    assert torch.equal(torch.get_rng_state(), rng)
    assert isinstance(regime.attack, Search) and regime.attack.steps == cfg.regime.attack_steps
    assert regime.val_attacks["search"].steps == cfg.regime.val_attack_steps
    assert regime.attack.stats.source.endswith("train")
    assert stats_path(cfg.data, cfg.paths.cache_dir).is_file()


def table_c_job(label, regime, ade, mr, seed=0, group="g", scenes=("a", "a", "b", "c"), spread=None):
    """A job as table_c.evaluate_job returns it: metrics and per-scene records (one agent per record;
    record i's minADE_5 is ade + spread[i], so the records average to ade when the spread sums to 0)."""
    spread = spread or [0.0] * len(scenes)

    def records(shift):
        ades = [ade + shift + d for d in spread]
        return {
            "scene": list(scenes),
            "agents": [1.0] * len(scenes),
            "minADE_5": ades,
            "minFDE_5": [2 * a for a in ades],
            "MR_5": [mr] * len(scenes),
            "ORR_5": [0.1] * len(scenes),
        }

    metrics = {"minADE_5": ade, "minFDE_5": 2 * ade, "MR_5": mr, "ORR_5": 0.1}
    return {
        "label": label,
        "regime": regime,
        "model": "M",
        "data": "d",
        "group": group,
        "seed": seed,
        "num_samples": 5,
        "results": {"none": metrics, "advdo_opt_init": {**metrics, "minADE_5": ade + 1}},
        "records": {"none": records(0.0), "advdo_opt_init": records(1.0)},
    }


def test_table_c_brackets_are_differences_to_the_benign_model():
    from benchmarks.table_c import table

    text = table(
        [table_c_job("Rob-ours", "adversarial", 2.38, 0.351), table_c_job("Benign", "benign", 1.83, 0.282)],
        replicates=200,
    )
    lines = text.splitlines()
    # the reference comes first; every record moved by the same amount: point intervals, significant
    benign_row = "| Benign | 1 | none | 1.83 [1.83, 1.83] | 3.66 [3.66, 3.66] | 28.2 % [28.2, 28.2] |"
    assert lines[4] == benign_row + " 10.0 % [10.0, 10.0] |"
    assert "| Rob-ours | 1 | none | 2.38 [2.38, 2.38] (+0.55 [+0.55, +0.55]*) |" in text
    assert "| Rob-ours | 1 | advdo_opt_init | 3.38 [3.38, 3.38] (+0.55 [+0.55, +0.55]*) |" in text
    assert "35.1 % [35.1, 35.1] (+6.9 % [+6.9, +6.9]*)" in text


def test_table_c_intervals_resample_scenes_not_records():
    """Two scenes of ten consecutive frames each, errors 1 and 3: resampling scenes gives an interval
    from about 1 to 3; resampling the 20 records as if independent would give about 2 +- 0.45."""
    from benchmarks.table_c import aggregate

    scenes = ["a"] * 10 + ["b"] * 10
    spread = [-1.0] * 10 + [1.0] * 10
    rob = table_c_job("Rob-ours", "adversarial", 2.0, 0.3, scenes=scenes, spread=spread)
    ade = aggregate([rob], replicates=400)["g"]["Rob-ours"]["cells"]["none"]["minADE_5"]
    assert ade["mean"] == pytest.approx(2.0) and ade["scenes"] == 2
    assert ade["lo"] < 1.2 and ade["hi"] > 2.8


def test_table_c_aggregates_seeds_with_paired_scene_intervals():
    from benchmarks.table_c import aggregate, table

    spread = [0.4, -0.4, 0.6, -0.6]  # scene-level noise shared by every model: cancels when paired
    rob = [
        table_c_job("Rob-ours", "adversarial", a, 0.3, s, spread=spread)
        for s, a in enumerate([2.3, 2.4, 2.35])
    ]
    benign = [
        table_c_job("Benign", "benign", a, 0.3, s, spread=spread) for s, a in enumerate([1.8, 1.85, 1.83])
    ]
    summary = aggregate(rob + benign, replicates=300)["g"]
    ade = summary["Rob-ours"]["cells"]["none"]["minADE_5"]
    assert ade["mean"] == pytest.approx(2.35) and ade["n"] == 3 and ade["seed_sd"] == pytest.approx(0.05)
    assert ade["lo"] < 2.2 and ade["hi"] > 2.5  # the scenes' spread
    assert ade["diff"] == pytest.approx(2.35 - 1.8266667, abs=1e-6)
    # paired over the same scenes, the shared scene noise cancels: a tight interval around the difference
    assert ade["diff_lo"] == pytest.approx(ade["diff"], abs=1e-6) and ade["diff_hi"] == pytest.approx(
        ade["diff"], abs=1e-6
    )
    assert "| Rob-ours | 3 | none | 2.35 [" in table(rob + benign, replicates=100)
    other_scenes = table_c_job("Benign", "benign", 1.8, 0.3, scenes=("x", "y", "z", "z"))
    unpaired = aggregate([rob[0], other_scenes], replicates=100)["g"]["Rob-ours"]["cells"]["none"]["minADE_5"]
    assert "lo" in unpaired and "diff_lo" not in unpaired  # no paired interval across other scenes


def test_table_c_groups_by_the_resolved_model_and_data_config():
    from benchmarks.table_c import group_key

    def key(*overrides):
        return group_key(compose_config("train", list(overrides)))

    assert key("model=agentformer") != key("model=agentformer_small")
    assert key("model=agentformer_small") != key("model=agentformer_small", "model.use_map=false")
    assert key("experiment=benign") == key("experiment=rob_ours") == key("experiment=rob_ours", "seed=3")
    assert key("data.num_workers=0") == key("data.num_workers=2")


def test_each_training_step_attacks_with_its_own_seed():
    """The training attack's noise (latent samples, random agent choice) is drawn per step, not seed 0."""
    batch = make_batch(6, 4, with_maps=False, seed=8)
    regime = Adversarial(AdvDO(steps=2, agent="random"), attack_steps=2)
    predictor = LSTMPredictor(hidden=8, latent=2)

    def adversarial(key):
        return regime.step_attack(key)(predictor, batch)

    first, again, other = adversarial((0, 0, 0)), adversarial((0, 0, 0)), adversarial((0, 1, 0))
    assert torch.equal(first.batch.hist, again.batch.hist)  # reproducible per step
    assert not torch.equal(first.adv_index, other.adv_index) or not torch.equal(
        first.batch.hist, other.batch.hist
    )
    seeds = {regime.step_attack((e, b, r)).seed for e in range(2) for b in range(3) for r in range(2)}
    assert len(seeds) == 12
    assert regime.attack.seed == 0  # the configured attack is left as it was


def test_robust_selection_needs_validation_attacks():
    with pytest.raises(ValueError, match="regime.selection=robust needs validation attacks"):
        Benign(selection="robust")
    with pytest.raises(ValueError, match="regime.selection must be one of"):
        Benign(selection="best")


def test_robust_runs_select_checkpoints_by_the_robust_criterion(tmp_path):
    """Adversarial runs keep the checkpoint with the best (clean + worst attacked) / 2, and the returned
    metrics are those of that checkpoint, not of the last epoch."""
    # mode=max selects the worse epoch, the first one here: the returned metrics must be validated again
    overrides = ["trainer.max_epochs=2", "callbacks.model_checkpoint.mode=max", *TINY, *CHEAP]
    cfg = compose_config(
        "train", [*overrides, "regime.val_attacks=[advdo_opt_init,search]"], output_dir=tmp_path
    )
    assert cfg.callbacks.model_checkpoint.monitor == "val/selection_minADE_5" == cfg.optimized_metric
    metrics, objects = train(cfg)
    worst = max(metrics["val_adv/advdo_opt_init/minADE_5"], metrics["val_adv/search/minADE_5"])
    clean = metrics["val_adv/clean/minADE_5"]  # every val batch is attacked here: the whole split
    assert clean == pytest.approx(metrics["val/minADE_5"], rel=1e-6)
    assert metrics["val/robust_minADE_5"] == pytest.approx((clean + worst) / 2, rel=1e-5)
    assert metrics["val/selection_minADE_5"] == metrics["val/robust_minADE_5"]
    ckpt = objects["trainer"].checkpoint_callback
    assert "epoch_000" in ckpt.best_model_path
    assert metrics["val/selection_minADE_5"] == pytest.approx(float(ckpt.best_model_score), rel=1e-5)


def test_robust_criterion_takes_its_clean_term_from_the_attacked_batches_only(tmp_path):
    """With regime.val_batches smaller than the val split, the attacked term covers the first batches
    only; its clean term must be the clean error of those same batches, not of the whole split (which
    once let the criterion fall below the clean error when the first batches were the easy ones)."""
    overrides = [*TINY, *CHEAP, "data.num_val=16", "data.eval_batch_size=8", "regime.val_batches=1"]
    cfg = compose_config("train", [*overrides, "regime.val_attacks=[search]"], output_dir=tmp_path)
    metrics, objects = train(cfg)
    module, datamodule = objects["module"], objects["datamodule"]
    first = next(iter(datamodule.val_dataloader()))
    alone = TrajectoryMetrics(5)
    module.eval()
    module._evaluate(first, 0, alone)  # the same seeded draws as validation's batch 0
    clean = metrics["val_adv/clean/minADE_5"]
    assert clean == pytest.approx(float(alone.compute()["minADE_5"]), rel=1e-5)
    assert abs(clean - metrics["val/minADE_5"]) > 1e-4  # two batches differ: the terms are not the same
    expected = (clean + metrics["val_adv/search/minADE_5"]) / 2
    assert metrics["val/robust_minADE_5"] == pytest.approx(expected, rel=1e-5)


def test_an_attack_named_clean_is_refused():
    with pytest.raises(ValueError, match="'clean' is taken"):
        Benign(val_attacks={"clean": AdvDO()})


# --- regimes beyond the paper ---------------------------------------------------------------------------


def test_hybrid_schedule_ramps_the_clean_weight():
    regime = Adversarial(AdvDO(), clean_weight=0.2, clean_weight_start=1.0, schedule_epochs=4)
    assert [regime.clean_weight_at(e) for e in (0, 2, 4, 9)] == pytest.approx([1.0, 0.6, 0.2, 0.2])
    batch = make_batch(4, 4, with_maps=False, seed=21)
    predictor = LSTMPredictor(hidden=8, latent=2)
    losses, info = regime.losses(predictor, batch, (2, 0, 0))
    assert info["clean_weight"] == pytest.approx(0.6)
    assert float(losses["loss"]) == pytest.approx(
        float(0.4 * losses["loss_adv"] + 0.6 * losses["loss_clean"]), rel=1e-5
    )
    assert Adversarial(AdvDO(), clean_weight=0.3).clean_weight_at(0) == 0.3  # no start: constant


def test_consistency_term_is_zero_without_perturbation_and_trains_the_model():
    batch = make_batch(4, 4, with_maps=False, seed=22)
    predictor = LSTMPredictor(hidden=8, latent=2).train()
    still, _ = Adversarial(AdvDO(), attack_steps=0, consistency_weight=1.0).losses(
        predictor, batch, (0, 0, 0)
    )
    assert float(still["consistency"]) == 0.0  # same input, same draws: the same predictions
    robust = Adversarial(AdvDO(), attack_steps=3, consistency_weight=2.0)
    torch.manual_seed(0)  # the predictor's loss draws from the global RNG: the same draws for both runs
    moved, _ = robust.losses(predictor, batch, (0, 0, 0))
    assert float(moved["consistency"]) > 0
    torch.manual_seed(0)
    plain, _ = Adversarial(AdvDO(), attack_steps=3).losses(predictor, batch, (0, 0, 0))
    assert float(moved["loss"]) == pytest.approx(float(plain["loss"] + 2.0 * moved["consistency"]), rel=1e-5)
    moved["loss"].backward()
    assert all(p.grad is not None for p in predictor.parameters() if p.requires_grad)


def test_augmentation_before_the_attack():
    """With 0 attack steps the adversarial batch is the augmented one: the loss is that batch's loss."""
    batch = make_batch(6, 4, with_maps=False, seed=23)
    augmenter = DirectionalAugment(steps=3)
    regime = Adversarial(AdvDO(), attack_steps=0, augmenter=augmenter, aug_prob=1.0)
    predictor = Deterministic()
    losses, info = regime.losses(predictor, batch, (0, 0, 0))
    assert info["augmented"] == 1.0
    g = torch.Generator().manual_seed(derive_seed(regime.seed, 3, 0, 0, 0))  # AUGMENT, key
    expected = predictor.loss(augmenter(batch, 1.0, g).batch)["loss"]
    assert float(losses["loss"]) == pytest.approx(float(expected), rel=1e-6)
    assert float(losses["loss"]) != pytest.approx(float(predictor.loss(batch)["loss"]), rel=1e-5)


def test_curriculum_ramps_attack_steps_and_eps():
    regime = Adversarial(AdvDO(), curriculum={"steps": [2, 10], "eps": [0.5, 1.0], "epochs": 4})
    attacks = [regime.step_attack((e, 0, 0)) for e in (0, 2, 4, 7)]
    assert [a.steps for a in attacks] == [2, 6, 10, 10]
    assert [a.eps for a in attacks] == pytest.approx([0.5, 0.75, 1.0, 1.0])
    assert regime.attack.steps == 30 and regime.attack.eps == 1.0  # the configured attack is unchanged
    with pytest.raises(ValueError, match="regime.curriculum.eps needs an attack with eps"):
        Adversarial(Search(bounds="physical"), curriculum={"eps": [0.5, 1.0], "epochs": 2})
    with pytest.raises(ValueError, match="unknown keys"):
        Adversarial(AdvDO(), curriculum={"step": [1, 2]})


def test_deterministic_attack_draws_the_same_latents_every_step():
    from tests.test_attacks import TinyPredictor

    batch = make_batch(3, 4, with_maps=False, seed=24)
    model = TinyPredictor().eval()
    regime = Adversarial(AdvDO(), deterministic_attack=True)
    fixed = regime.step_attack((0, 0, 0))
    assert fixed.fixed_latents and not regime.attack.__class__().fixed_latents
    first, second = fixed._predict(model, batch, 5, 0), fixed._predict(model, batch, 5, 0)
    assert torch.equal(first, second)
    free = AdvDO()
    assert not torch.equal(free._predict(model, batch, 5, 0), free._predict(model, batch, 5, 0))


def test_table_c_runs_subset_attacks_on_a_strided_subset_of_every_scene(tmp_path, data_root, cache_dir):
    """The adaptive-style subset is every 8th record of each val scene (all scenes), not the first batches:
    real nuScenes val, whose scenes are runs of consecutive frames, with the released LSTM."""
    import shutil

    import numpy as np
    from omegaconf import OmegaConf

    from benchmarks.table_c import evaluate_job
    from data.datamodule import strided

    job = tmp_path / "0"
    overrides = ["data=nuscenes", "data.test_split=val", "data.use_maps=false", "data.eval_batch_size=64"]
    overrides += ["model=lstm", "regime=benign", "logger=none", "robustness.attacks=[]"]
    cfg = compose_config("train", [*overrides, f"paths.cache_dir={cache_dir}"], output_dir=job)
    (job / ".hydra").mkdir(parents=True)
    OmegaConf.save(cfg, job / ".hydra" / "config.yaml")
    (job / "checkpoints").mkdir()
    shutil.copy("pretrained/lstm_nuscenes.ckpt", job / "checkpoints" / "last.ckpt")
    out = evaluate_job(job, ["none", "advdo_opt_init"], 1, 1, ("advdo_opt_init",), 8)
    assert list(out["results"]) == ["none", "advdo_opt_init"]
    assert out["results"]["none"]["scenes"] == 64  # --max-batches 1: the first batch
    val = datamodule_from_config(cfg.data, cache_dir).dataset("test")
    subset = strided(val, 8)
    expected = set(zip(subset.arrays.scene_name, np.asarray(subset.arrays.frame).tolist(), strict=True))
    rows = out["records"]["advdo_opt_init"]
    got = list(zip(rows["scene"], rows["frame"], strict=True))
    assert set(got) <= expected and len(got) == len(set(got))  # stride-8 records, each once
    assert len(set(rows["scene"])) > 100  # of 185; the first 579 records of val hold 35
