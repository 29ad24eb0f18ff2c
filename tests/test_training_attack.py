"""benchmarks.training_attack: the training attack's effect on the training loss, measured honestly."""

import pytest
import torch

from benchmarks import training_attack


@pytest.fixture(scope="module")
def runs():
    args = ["--steps", "0", "3", "--batches", "1", "--batch", "8"]
    return {r["steps"]: r for r in training_attack.main(args)["runs"]}


def test_zero_steps_leave_every_loss_term_as_it_was(runs):
    assert runs[0]["adversarial"] == runs[0]["clean"]


def test_the_attack_raises_the_loss_and_both_runs_start_from_the_same_weights(runs):
    assert runs[3]["clean"] == pytest.approx(runs[0]["clean"])  # same model, batch and seed
    assert runs[3]["attacked_scenes"] > 0
    assert runs[3]["adversarial"]["loss"] > runs[3]["clean"]["loss"]
    assert runs[3]["adversarial_over_clean"]["loss"] == pytest.approx(
        runs[3]["adversarial"]["loss"] / runs[3]["clean"]["loss"]
    )


def test_an_unknown_victim_is_named():
    with pytest.raises(SystemExit, match="no conf/victim/nope.yaml"):
        training_attack.main(["--victim", "nope"])


def test_init_ckpt_measures_the_given_weights(runs, tmp_path):
    """A robust row is compared with its Benign control by measuring each one's weights: --init-ckpt
    must replace the weights the runs start from (here: the default model's, halved)."""
    import lightning as L
    import torch

    from benchmarks.robust_training import config
    from data.datamodule import datamodule_from_config
    from train import build_module

    cfg = config(["data.batch_size=8", "experiment=rob_ours"])
    L.seed_everything(0)
    module = build_module(cfg, datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=0))
    halved = {f"predictor.{k}": v * 0.5 for k, v in module.predictor.state_dict().items()}
    torch.save({"state_dict": halved}, tmp_path / "halved.ckpt")
    args = ["--steps", "0", "--batches", "1", "--batch", "8", "--init-ckpt", str(tmp_path / "halved.ckpt")]
    (run,) = training_attack.main(args)["runs"]
    assert run["clean"]["loss"] != pytest.approx(runs[0]["clean"]["loss"])
    with pytest.raises(SystemExit, match="--init-ckpt 'missing.ckpt': no such file"):
        training_attack.main(["--init-ckpt", "missing.ckpt"])


def test_split_val_measures_other_records(runs):
    """--split val scores records no row trained on: a run that ignored it would score train's again."""
    (run,) = training_attack.main(["--steps", "0", "--batches", "1", "--batch", "8", "--split", "val"])[
        "runs"
    ]
    assert run["split"] == "val" and runs[0]["split"] == "train"
    assert run["clean"]["loss"] != pytest.approx(runs[0]["clean"]["loss"])


def test_fit_steps_fit_the_fixed_examples():
    """--fit-steps fine-tunes on one batch of held-fixed examples: their loss must fall (a loop that
    forgot the optimiser step would leave it where it was)."""
    result = training_attack.main(["--steps", "3", "--batches", "1", "--batch", "8", "--fit-steps", "20"])
    trace = result["fit"]["trace"]
    assert trace["step"] == [0, 10, 20]
    assert trace["adversarial"][-1] < 0.9 * trace["adversarial"][0]
    assert result["fit"]["first_step_grad_norm"] and all(
        v >= 0 for v in result["fit"]["first_step_grad_norm"].values()
    )


def test_grad_norm_blocks_split_containers_and_cover_every_parameter():
    """Per-block gradient norms: a ModuleDict's entries are separate blocks (Trajectron++'s per-node-type
    models were one block before), and the blocks' squares add up to the whole gradient's."""
    net = torch.nn.Module()
    net.scale = torch.nn.Parameter(torch.tensor(2.0))
    net.models = torch.nn.ModuleDict({"VEHICLE": torch.nn.Linear(3, 2), "PEDESTRIAN": torch.nn.Linear(3, 2)})
    net.head = torch.nn.Linear(2, 1)
    net.predictor = torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Linear(3, 3))
    x = net.predictor(torch.randn(4, 3))
    (net.scale * net.head(net.models["VEHICLE"](x) + 3 * net.models["PEDESTRIAN"](x))).sum().backward()
    norms = training_attack.grad_norm_blocks(net)
    assert set(norms) == {
        "(own)",
        "models.VEHICLE",
        "models.PEDESTRIAN",
        "head",
        "predictor.0",
        "predictor.1",
    }
    total = sum(float(p.grad.norm()) ** 2 for p in net.parameters()) ** 0.5
    assert sum(v**2 for v in norms.values()) ** 0.5 == pytest.approx(total)
    assert norms["models.PEDESTRIAN"] > norms["models.VEHICLE"]
