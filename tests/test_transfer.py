"""Transfer matrix: its diagonal is the white-box eval.py result, off-diagonal cells score a source's
adversarial histories (computed once) on the target."""

import json

import pytest
import torch

from benchmarks.transfer import (
    CachedTransfer,
    cell_label,
    heatmaps,
    markdown,
    summarise,
    transfer,
    weak_sources,
)
from eval import evaluate
from tests.helpers import compose_config
from train import train

TINY = ["data.num_train=16", "data.num_val=8", "data.num_test=16", "data.batch_size=8", "logger=none"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Two tiny trained LSTMs (different seeds) on the generator: (paths, run dir)."""
    root = tmp_path_factory.mktemp("transfer")
    paths = []
    for seed, hidden in ((0, 8), (1, 12)):
        cfg = compose_config(
            "train",
            [
                "regime=benign",
                "trainer.max_epochs=1",
                f"seed={seed}",
                f"model.hidden={hidden}",
                "robustness.attacks=[]",
                *TINY,
            ],
            output_dir=root / f"m{seed}",
        )
        train(cfg)
        paths.append(str(root / f"m{seed}" / "checkpoints" / "last.ckpt"))
    return paths, root


def eval_cfg(tmp_path, *extra):
    return compose_config(
        "eval",
        [
            "data.num_test=16",
            "data.eval_batch_size=8",
            "eval.figures=0",
            "eval.progress=false",
            "logger=none",
            *extra,
        ],
        output_dir=tmp_path,
    )


@pytest.mark.slow
def test_diagonal_equals_white_box_eval(checkpoints, tmp_path):
    ckpts, _ = checkpoints
    # tight hard bounds: the violation rate depends on them, so a transfer run that ignored eval.bounds
    # (eval.py passes them) would differ from eval.py on VR
    tight = ["+eval.bounds.curvature_max=0.02", "+eval.bounds.acc_max=0.5", "+eval.bounds.acc_min=-0.5"]
    cfg = eval_cfg(tmp_path, "+attack_overrides.opt_init.steps=3", *tight)
    result = transfer(cfg, ckpts, "opt_init")
    names = list(result["models"])
    for name, ckpt in zip(names, ckpts, strict=True):
        white = evaluate(
            eval_cfg(
                tmp_path / name,
                f"ckpt_path={ckpt}",
                "attacks=[opt_init]",
                "+attack_overrides.opt_init.steps=3",
                *tight,
            )
        )
        cell = result["cells"][name][name]
        for key in ("minADE_5", "minFDE_5", "MR_5", "minADE_5_change", "attacked", "VR", "VR_curvature"):
            assert cell[key] == pytest.approx(white["opt_init"][key], rel=1e-6), key
        assert result["increase"]["minADE_5"][name][name] == pytest.approx(
            white["opt_init"]["minADE_5_change"], rel=1e-6
        )
        assert result["transfer_rate"]["minADE_5"][name][name] == pytest.approx(1.0)
    a, b = names
    # cell (a, b) recomputed without the benchmark: a's adversarial histories, b's predictions, minADE by
    # hand over the attacked scenes' scored agents
    expected = independent_increase(cfg, ckpts[0], ckpts[1])
    assert result["increase"]["minADE_5"][a][b] == pytest.approx(expected, rel=1e-5)
    assert result["cells"][a][b]["attacked"] == result["cells"][a][a]["attacked"]  # same scenes and agents
    for kind in ("increase_ci", "transfer_rate_ci"):  # paired scene-bootstrap CIs around every cell
        for s in names:
            for t in names:
                ci = result[kind]["minADE_5"][s][t]
                value = result[kind.removesuffix("_ci")]["minADE_5"][s][t]
                assert (
                    ci["lo"] <= value + 1e-9
                    and value <= ci["hi"] + 1e-9
                    and ci["value"] == pytest.approx(value, rel=1e-3, abs=1e-6)
                )
    diagonal = result["transfer_rate_ci"]["minADE_5"][a][a]
    assert diagonal["lo"] == pytest.approx(1.0) and diagonal["hi"] == pytest.approx(1.0)
    text = markdown(result)
    # the diagonal rate is 1 (marked † when the tiny setup's white-box increase is not clearly above 5 %)
    mark = " †" if a in result["weak_sources"]["minADE_5"] else ""
    assert "## minADE_5" in text and f"| {a}{mark} | 1.00{mark.strip()}" in text
    paths = heatmaps(result, tmp_path)
    assert [p.name for p in paths] == [f"transfer_{k}.png" for k in result["transfer_rate"]]
    json.dumps(result)  # serialisable


def independent_increase(cfg, source_ckpt: str, target_ckpt: str) -> float:
    """minADE_5 of the target on the source's adversarial histories over its clean minADE_5, minus 1, by
    hand: the attack as eval.py configures it, the target's predictions seeded per batch as
    evaluate_attacks draws them, per-agent errors summed over the attacked scenes' scored agents."""
    from hydra.utils import instantiate
    from omegaconf import open_dict

    from eval import attack_configs, scored_loader
    from trainers.metrics import per_agent_errors
    from trainers.module import load_predictor
    from trainers.robustness import _predict

    with open_dict(cfg):
        cfg.attacks = ["opt_init"]
        cfg.attack = None
    (node,) = attack_configs(cfg).values()
    source, _ = load_predictor(source_ckpt)
    target, _ = load_predictor(target_ckpt)
    source.eval()
    target.eval()
    attack = instantiate(node)
    seed = cfg.get("seed") or 0
    sums = torch.zeros(2, dtype=torch.float64)
    for i, batch in enumerate(scored_loader(cfg)):
        result = attack(source, batch)
        scored = (batch.pred_mask & result.attacked[:, None]).to(torch.float64)
        for j, inputs in enumerate((result.batch, batch)):
            errors = per_agent_errors(_predict(target, inputs, 5, seed, i, 1), batch)["minADE"]
            sums[j] += (errors.to(torch.float64) * scored).sum()
    return float(sums[0] / sums[1] - 1)


def test_cached_transfer_attacks_the_source_once_per_batch(checkpoints):
    from tests.factories import make_batch
    from trainers.module import load_predictor

    ckpts, _ = checkpoints
    source, _ = load_predictor(ckpts[0])
    target, _ = load_predictor(ckpts[1])
    calls = []

    class Recording:
        num_frames = 1

        def __call__(self, predictor, batch):
            from advdo.advdo import AdvDO

            calls.append(predictor)
            return AdvDO(steps=2)(predictor, batch)

    attack = CachedTransfer(source, Recording())
    batch = make_batch(3, 4, with_maps=False, seed=5)
    first, again = attack(target, batch), attack(source, batch)
    assert calls == [source]  # the source was attacked, once; the target never
    assert torch.equal(first.batch.hist, again.batch.hist)
    assert torch.equal(first.batch.fut, batch.fut)


def test_rows_split_over_processes_merge_into_the_whole_matrix(checkpoints, tmp_path):
    from benchmarks.transfer import merge

    ckpts, _ = checkpoints
    cfg = eval_cfg(tmp_path, "+attack_overrides.opt_init.steps=2")
    whole = transfer(cfg, ckpts, "opt_init")
    parts = [
        transfer(eval_cfg(tmp_path, "+attack_overrides.opt_init.steps=2"), ckpts, "opt_init", [c])
        for c in ckpts
    ]
    assert [list(p["cells"]) for p in parts] == [[n] for n in whole["models"]]
    merged = merge(parts[::-1])
    assert list(merged["cells"]) == list(whole["models"])  # rows back in --ckpts order
    for kind in ("transfer_rate", "increase"):
        key = "minADE_5"
        for s, row in whole[kind][key].items():
            assert merged[kind][key][s] == pytest.approx(row)


def test_a_source_with_a_negligible_white_box_increase_is_marked_not_rated(tmp_path):
    def cell(attacked, clean):
        return {"minADE_5": attacked, "benign/minADE_5": clean}

    cells = {  # a: +30 % white box; b: +2 % white box (its rates would be 5x the target's increase)
        "a": {"a": cell(2.6, 2.0), "b": cell(2.2, 2.0)},
        "b": {"a": cell(2.2, 2.0), "b": cell(2.04, 2.0)},
    }
    out = summarise("opt_init", {"a": "a.ckpt", "b": "b.ckpt"}, cells, {}, 5)
    assert out["weak_sources"]["minADE_5"] == ["b"]
    assert out["transfer_rate"]["minADE_5"]["b"]["a"] == pytest.approx(5.0)  # the meaningless ratio
    text = markdown(out)
    assert "| b † |" in text and "| a |" in text
    heatmaps(out, tmp_path)
    # with a CI the lower end decides: a point estimate of +30 % whose CI reaches +1 % is weak too
    inc = out["increase"]["minADE_5"]
    assert weak_sources(inc, {"a": {"a": {"lo": 0.01}}, "b": {"b": {"lo": 0.06}}}) == ["a"]


def test_heatmap_cells_show_the_rate_its_interval_and_the_increase():
    """Each heatmap cell carries the rate's scene-bootstrap CI (the issue asks for one on every rate); a
    weak source's rate is not printed at all."""
    assert cell_label(0.97, {"lo": 0.9, "hi": 1.04}, 29.4, weak=False) == "0.97\n[0.90, 1.04]\n(+29 %)"
    assert cell_label(1.0, None, 30.0, weak=False) == "1.00\n(+30 %)"
    assert cell_label(3.1, {"lo": -5.0, "hi": 9.0}, 2.0, weak=True) == "n/m\n(+2 %)"
