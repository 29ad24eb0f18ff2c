"""eval.py end to end (generator and nuScenes), and the robustness tables matching robustness.json."""

import json
import math

import pytest
import torch
from hydra.utils import instantiate

from advdo.advdo import AdvDO
from advdo.bounds import PhysicalBounds, physical_violated
from advdo.scenes import NoAttack
from advdo.search import Search
from eval import attack_file, evaluate, scored_loader
from models.constant_velocity import ConstantVelocity
from tests.factories import make_batch
from tests.helpers import compose_config
from train import train
from trainers.metrics import TrajectoryMetrics, per_agent_errors
from trainers.module import load_predictor
from trainers.robustness import evaluate_attacks, format_table, format_value, prediction_seed

TINY = ["data.num_train=48", "data.num_test=24", "data.eval_batch_size=12", "eval.figures=1"]
FIVE = "attacks=[none,search,search_star,opt_end,opt_init]"
KEYS = {
    "minADE_5",
    "minFDE_5",
    "MR_5",
    "MR_steps_5",
    "ORR_5",
    "ORR_steps_5",
    "motion/minADE_5",
    "motion/minFDE_5",
    "motion/MR_5",
    "motion/ORR_5",
    "interaction/minADE_5",
    "interaction/minFDE_5",
    "interaction/MR_5",
    "interaction/ORR_5",
    "benign/minADE_5",
    "all_scenes/minADE_5",
    "minADE_5_change",
    "VR",
    "VR_curvature",
    "VR_acceleration",
    "VR_unattacked",
    "deviation_mean",
    "deviation_max",
    "similarity/dtw",
    "similarity/frechet",
    "similarity/pcm",
    "similarity/area",
    "similarity/curve_length",
    "scenes",
    "attacked",
    "changed",
    "skipped/too_few_scored",
    "skipped/no_eligible_agent",
}


def clean_metrics(predictor, cfg, max_batches, attacked_only, seed=0):
    """The benign metrics computed directly: batch i sampled under prediction_seed(seed, i) (documented)."""
    metrics = TrajectoryMetrics(cfg.data.num_samples)
    for i, batch in enumerate(scored_loader(cfg)):
        if max_batches is not None and i >= max_batches:
            break
        torch.manual_seed(prediction_seed(seed, i))
        with torch.no_grad():
            samples = predictor.eval()(batch, num_samples=cfg.data.num_samples).samples
        mask = None
        if attacked_only:
            mask = NoAttack()(predictor, batch).attacked[:, None].expand(-1, batch.num_agents)
        metrics.update(samples, batch, mask)
    return {k: float(v) for k, v in metrics.compute().items()}


def test_score_draws_average_the_metrics_over_independent_latent_draws(tmp_path):
    cfg = compose_config(
        "eval", [*TINY, "model=lstm", "model.hidden=16", "attacks=[none]"], output_dir=tmp_path
    )
    torch.manual_seed(0)
    predictor = instantiate(cfg.model)  # untrained LSTM CVAE: its samples depend on the latent draw
    loader = scored_loader(cfg)
    single, drawn = ({"none": NoAttack()}, {})
    one = evaluate_attacks(predictor, loader, single, 5, max_batches=2, progress=False)["none"]
    two = evaluate_attacks(
        predictor, loader, single, 5, max_batches=2, progress=False, records=drawn, score_draws=2
    )["none"]
    # by hand: each agent's best-of-5 error under draw 0 (the single-draw seed) and under draw 1, averaged
    errors, misses, agents = 0.0, 0.0, 0.0
    for i, batch in enumerate(loader):
        if i >= 2:
            break
        mask = batch.pred_mask & NoAttack()(predictor, batch).attacked[:, None]
        for draw in (0, 1):
            torch.manual_seed(prediction_seed(0, i, draw))
            with torch.no_grad():
                samples = predictor.eval()(batch, num_samples=5).samples
            per_agent = per_agent_errors(samples, batch)
            errors += 0.5 * float((per_agent["minADE"] * mask).sum())
            misses += 0.5 * float((per_agent["MR"] * mask).sum())
        agents += float(mask.sum())
    assert two["minADE_5"] == pytest.approx(errors / agents, rel=1e-6)
    assert two["MR_5"] == pytest.approx(misses / agents, rel=1e-6)
    assert abs(two["MR_5"] - one["MR_5"]) > 0.005  # the second draw counts (misses flip between draws)
    assert two["agents"] == one["agents"] == agents  # agents are counted once, not once per draw
    assert sum(drawn["none"]["minADE_5"]) / sum(drawn["none"]["agents"]) == pytest.approx(two["minADE_5"])
    with pytest.raises(ValueError, match="eval.score_draws"):
        evaluate_attacks(predictor, loader, single, 5, max_batches=1, progress=False, score_draws=0)


def markdown_tables(text):
    """{(attack, column): cell} of every table in robustness.md."""
    cells, header = {}, None
    for line in text.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        row = [c.strip() for c in line.strip("|").split("|")]
        if header is None:
            header = row
        elif not set(row[0]) <= set("-:"):
            cells.update({(row[0], col): cell for col, cell in zip(header[1:], row[1:], strict=True)})
    return cells


def assert_markdown_matches(text, results):
    cells = markdown_tables(text)
    assert cells, "no tables in robustness.md"
    for (attack, key), cell in cells.items():
        if cell == "-":  # the row does not have this column (e.g. within_eps of search)
            assert key not in results[attack], (attack, key)
            continue
        value = results[attack][key]
        if cell.endswith("%"):
            assert float(cell.rstrip(" %")) / 100 == pytest.approx(value, abs=5.1e-4), (attack, key)
        else:
            assert float(cell) == pytest.approx(value, abs=5.1e-4), (attack, key)
    for column in ("minADE_5", "MR_5", "ORR_5", "VR", "motion/minADE_5", "interaction/minADE_5"):
        assert all((attack, column) in cells for attack in results), column


def test_attack_names():
    assert attack_file("opt_init") == "advdo_opt_init"
    assert attack_file("advdo_opt_end") == "advdo_opt_end"
    with pytest.raises(ValueError, match=r"unknown attack 'pgd'.*opt_init.*advdo_sequential"):
        attack_file("pgd")


def test_format_table_percent_and_missing():
    results = {"a": {"minADE_5": 1.23456, "MR_5": 0.25}, "b": {"minADE_5": 2.0}}
    table = format_table(results, ("minADE_{K}", "MR_{K}", "ORR_{K}"))
    assert table.splitlines()[0] == "| attack | minADE_5 | MR_5 |"
    assert "| a | 1.235 | 25.0 % |" in table and "| b | 2.000 | - |" in table
    assert format_value("skipped/too_few_scored", 3.0) == "3"


def test_search_star_is_not_blocked_by_future_only_violations():
    """A jump late in the (unchangeable) future must not stop search_star perturbing the history."""
    batch = make_batch(4, 4, with_maps=False, seed=3)
    fut = batch.fut.clone()
    fut[:, :, 8:] += torch.tensor([0.0, 3.0])  # a 3 m sideways jump between future steps 7 and 8
    jumped = batch.replace(fut=fut)
    result = Search(bounds="physical")(ConstantVelocity(12, 5), jumped)
    rows = torch.arange(4)
    adv = result.adv_index.clamp(min=0)
    track = torch.cat([jumped.hist[rows, adv], fut[rows, adv]], 1)
    ones = torch.ones(track.shape[:2], dtype=torch.bool)
    assert physical_violated(track, ones, 0.5, PhysicalBounds()).all()  # the whole track violates
    assert not result.diagnostics["original_infeasible"].any()
    assert (result.diagnostics["best_step"] > 0).all()
    perturbed = torch.cat([result.batch.hist[rows, adv], fut[rows, adv]], 1)[:, :6]
    assert not physical_violated(perturbed, ones[:, :6], 0.5, PhysicalBounds()).any()


@pytest.mark.slow
def test_constant_velocity_on_generator(tmp_path):
    cfg = compose_config("eval", [*TINY, FIVE, "eval.max_batches=2"], output_dir=tmp_path)
    results = evaluate(cfg)
    saved = json.loads((tmp_path / "robustness.json").read_text())
    assert all(saved[name] == pytest.approx(results[name]) for name in results)
    assert list(saved) == ["none", "search", "search_star", "opt_end", "opt_init"]
    for name, metrics in saved.items():
        assert KEYS <= set(metrics), (name, KEYS - set(metrics))
        skipped = sum(
            metrics[f"skipped/{r}"] for r in ("too_few_scored", "no_eligible_agent", "no_feasible_agent")
        )
        assert metrics["attacked"] + skipped == metrics["scenes"]
        assert metrics["agents"] == saved["none"]["agents"]  # every row scores the same agents
        assert (tmp_path / "figures" / f"{name}_0.png").stat().st_size > 10_000
        assert metrics["benign/minADE_5"] == pytest.approx(saved["none"]["minADE_5"])
    assert_markdown_matches((tmp_path / "robustness.md").read_text(), saved)
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))

    predictor = instantiate(cfg.model)
    none = saved["none"]
    assert none["minADE_5"] == pytest.approx(clean_metrics(predictor, cfg, 2, attacked_only=True)["minADE_5"])
    whole = clean_metrics(predictor, cfg, 2, attacked_only=False)
    for key in ("minADE_5", "minFDE_5", "MR_5", "ORR_5"):
        assert none[f"all_scenes/{key}"] == pytest.approx(whole[key], abs=1e-6)
    opt_init = saved["opt_init"]
    assert opt_init["minADE_5"] > none["minADE_5"] and opt_init["motion/minADE_5"] > none["motion/minADE_5"]
    # constant velocity has no interaction: the other agents' predictions cannot change
    assert opt_init["interaction/minADE_5"] == pytest.approx(none["interaction/minADE_5"])
    # adversaries are picked among histories with a bounded fit; AdvDO keeps them feasible, within eps
    # of the original and driving forward
    for name in ("opt_init", "opt_end"):
        m = saved[name]
        assert m["changed"] > 0.5 * m["attacked"]
        assert m["VR_unattacked"] == 0 and m["VR"] <= 0.01
        assert m["within_eps"] == 1 and m["reversing"] == 0 and m["fit_error"] <= 0.1
        assert 0 < m["deviation_max"] <= 1.0 + 1e-4
    assert 0 <= none["VR_candidates"] < 1


@pytest.mark.slow
def test_lstm_checkpoint_and_consecutive_frames(tmp_path):
    train_cfg = compose_config(
        "train",
        [
            "model=lstm",
            "model.hidden=16",
            "trainer.max_epochs=1",
            "data.num_train=32",
            "data.num_val=8",
            "data.num_test=8",
            "data.batch_size=16",
            "logger=none",
            "test=false",
        ],
        output_dir=tmp_path / "train",
    )
    train(train_cfg)
    ckpt = tmp_path / "train" / "checkpoints" / "last.ckpt"
    overrides = [
        *TINY,
        f"ckpt_path={ckpt}",
        "attacks=[none,opt_init,sequential]",
        "eval.max_batches=1",
        "+attack_overrides.sequential.steps=5",
        "logger=none",
    ]
    cfg = compose_config("eval", overrides, output_dir=tmp_path / "eval")
    results = evaluate(cfg)
    predictor, _ = load_predictor(ckpt)
    clean = clean_metrics(predictor, cfg, 1, attacked_only=True)
    assert results["none"]["minADE_5"] == pytest.approx(clean["minADE_5"], rel=1e-6)
    assert results["opt_init"]["minADE_5"] > results["none"]["minADE_5"]
    seq = results["sequential"]
    assert seq["minADE_5"] > seq["benign/minADE_5"]
    assert seq["agents"] == seq["motion/agents"] + seq["interaction/agents"]
    assert seq["motion/agents"] == 6 * seq["attacked"]  # one adversarial agent scored in each of 6 windows
    assert (tmp_path / "eval" / "figures" / "sequential_0.png").is_file()
    assert_markdown_matches((tmp_path / "eval" / "robustness.md").read_text(), results)

    bad = compose_config("eval", [*overrides, "data.fut_len=6"], output_dir=tmp_path / "bad")
    with pytest.raises(ValueError, match=r"trained with fut_len=12, but data.fut_len=6"):
        evaluate(bad)
    bad = compose_config("eval", [*TINY, "attacks=[none,pgd]"], output_dir=tmp_path / "bad")
    with pytest.raises(ValueError, match="unknown attack 'pgd'"):
        evaluate(bad)


def test_single_attack_from_the_attack_group(tmp_path):
    cfg = compose_config(
        "eval",
        [*TINY, "attack=advdo_opt_end", "attack.steps=3", "eval.max_batches=1", "logger=none"],
        output_dir=tmp_path,
    )
    results = evaluate(cfg)
    assert list(results) == ["attack"]  # named after the file when run by Hydra (runtime choices)
    assert "steps: 3" in (tmp_path / "attacks.yaml").read_text()


@pytest.mark.slow
@pytest.mark.real_data
def test_nuscenes_val_constant_velocity(data_root, cache_dir, tmp_path):
    overrides = [
        "data=nuscenes",
        f"data.root={data_root}",
        "data.test_split=val",
        "model=constant_velocity",
        "attacks=[none,search_star,opt_init]",
        "eval.max_batches=2",
        "eval.figures=1",
        "logger=none",
    ]
    cfg = compose_config("eval", overrides, output_dir=tmp_path)
    cfg.paths.cache_dir = str(cache_dir)
    results = evaluate(cfg)
    none, opt_init = results["none"], results["opt_init"]
    assert none["scenes"] == 64 and none["attacked"] > 0
    assert none["skipped/too_few_scored"] > 0  # nuScenes frames with a single scored agent are counted
    assert opt_init["minADE_5"] > 1.1 * none["minADE_5"]
    # real annotations: the adversaries have a bounded fit, and their adversarial histories keep it
    assert opt_init["VR_unattacked"] == 0 and opt_init["VR"] <= 0.01 and opt_init["within_eps"] == 1
    assert {"ORR_5", "motion/ORR_5"} <= set(none)
    assert_markdown_matches((tmp_path / "robustness.md").read_text(), results)


def test_undefined_curve_similarities_are_counted_not_averaged():
    """The curve-length measure divides by the track's extent per axis: a track along x is undefined."""
    from tests.test_realistic_advdo import two_car_scene

    scene = two_car_scene()
    out = evaluate_attacks(
        ConstantVelocity(12, 5),
        [scene, scene],
        {"opt_init": AdvDO(steps=5, agent="first")},
        5,
        progress=False,
    )["opt_init"]
    assert out["changed"] == 2
    assert out["similarity_undefined/curve_length"] == 2 and "similarity/curve_length" not in out
    assert out["similarity_undefined/frechet"] == 0 and math.isfinite(out["similarity/frechet"])


class NoisyVelocity(ConstantVelocity):
    """Constant velocity plus latent-like noise from the global RNG: a stochastic predictor whose draws
    can be told apart."""

    def forward(self, batch, num_samples=None):
        pred = super().forward(batch, num_samples)
        return pred.__class__(samples=pred.samples + torch.randn(pred.samples.shape), probs=pred.probs)


class SeenDraws:
    """The benign row, after a predictor call under `attack_mode(predictor, seed)`, the draws an attack
    with this seed optimises against."""

    def __init__(self, seed: int) -> None:
        self.seed, self.seen = seed, []

    def __call__(self, predictor, batch):
        from advdo.scenes import attack_mode

        with attack_mode(predictor, self.seed):  # grad enabled, as in an attack's steps
            self.seen.append(predictor(batch, num_samples=5).samples.detach())
        return NoAttack()(predictor, batch)


def test_scored_predictions_never_reuse_an_attacks_draws():
    """An attack seeded s optimises under manual_seed(s); the evaluation must not score batch i with the
    same latent draws for any small s (it used seed + i: batch 0 of an eval with seed 0 collided)."""
    batch = make_batch(batch_size=3, num_agents=4)
    predictor = NoisyVelocity()
    scored = []
    original = predictor.forward

    def recording(b, num_samples=None):
        out = original(b, num_samples)
        if not torch.is_grad_enabled():  # the evaluation's own (no-grad) calls, not the attack's
            scored.append(out.samples)
        return out

    predictor.forward = recording
    for seed in (0, 1):
        attacks = {f"seen{s}": SeenDraws(s) for s in range(3)}
        scored.clear()
        evaluate_attacks(predictor, [batch, batch], attacks, 5, progress=False, seed=seed)
        seen = [x for attack in attacks.values() for x in attack.seen]
        assert scored and seen
        for attack_draw in seen:
            assert not any(torch.equal(attack_draw, draw) for draw in scored)
    # and the scored draws are reproducible: a second evaluation with the same seed scores the same draws
    scored.clear()
    evaluate_attacks(predictor, [batch], {"seen0": SeenDraws(0)}, 5, progress=False, seed=0)
    first = list(scored)
    scored.clear()
    evaluate_attacks(predictor, [batch], {"seen0": SeenDraws(0)}, 5, progress=False, seed=0)
    assert all(torch.equal(a, b) for a, b in zip(first, scored, strict=True))


def test_evaluation_logs_its_progress_when_the_output_is_not_a_terminal(caplog):
    """A 70-minute adaptive evaluation under nohup or the grid (job.log) must say where it is: without
    a terminal (pytest captures stderr) progress=True logs batch i/N lines with the time left, the last
    batch always, instead of drawing a bar nobody sees."""
    batch = make_batch(2, 3, with_maps=False, seed=3)
    batches = [batch, batch, batch, batch]
    with caplog.at_level("INFO", logger="trainers.progress"):
        evaluate_attacks(ConstantVelocity(), batches, {"none": NoAttack()}, 5, progress_interval_s=0)
    lines = [r.getMessage() for r in caplog.records if r.name == "trainers.progress"]
    assert [line.split(": ", 1)[1].split(" (")[0] for line in lines] == [f"batch {i}/4" for i in (1, 2, 3, 4)]
    assert lines[0].startswith("evaluation (none): ") and "(25 %)" in lines[0]
    assert lines[-1].endswith("~0.0 min left in the run")
    caplog.clear()
    with caplog.at_level("INFO", logger="trainers.progress"):  # a long interval: only the last batch
        evaluate_attacks(ConstantVelocity(), batches, {"none": NoAttack()}, 5, progress_interval_s=3600)
    lines = [r.getMessage() for r in caplog.records if r.name == "trainers.progress"]
    assert len(lines) == 1 and "batch 4/4" in lines[0]
