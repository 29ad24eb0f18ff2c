"""Every option of every config group composes and resolves with the root configs."""

import pytest
import torch
from omegaconf import OmegaConf

from tests.helpers import CONF, compose_config, config_options


def _root_config_using(group: str) -> str:
    for root in ("train", "eval", "planning"):
        path = CONF / f"{root}.yaml"
        if path.exists() and f"- {group}:" in path.read_text():
            return root
    raise AssertionError(
        f"config group {group!r} is not in the defaults of train.yaml, eval.yaml or planning.yaml"
    )


@pytest.mark.parametrize("group, option", config_options(), ids=lambda v: str(v))
def test_every_option_composes(group, option, tmp_path):
    cfg = compose_config(_root_config_using(group), [f"{group}={option}"], output_dir=tmp_path)
    container = OmegaConf.to_container(cfg, resolve=True)
    assert container["data"]["hist_len"] > 0
    if "model" in container:
        assert "_target_" in container["model"]


def test_data_keys_models_rely_on():
    for data in ("synthetic", "nuscenes", "eth_ucy"):
        cfg = compose_config("train", [f"data={data}"])
        for key in ("hist_len", "fut_len", "dt", "num_samples", "has_maps"):
            assert key in cfg.data, f"conf/data/{data}.yaml lacks {key}"


# --- every model / attack / regime option instantiates and runs on a tiny batch --------------------------

SCENES = ["data=synthetic", "data.num_train=8", "data.num_val=4", "data.num_test=4", "data.batch_size=4"]


def options(group: str) -> list[str]:
    return [option for g, option in config_options() if g == group]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A composed config, its datamodule and one training batch of 4 generated scenes."""
    from data.datamodule import datamodule_from_config

    out = tmp_path_factory.mktemp("configs")
    cfg = compose_config("train", SCENES, output_dir=out)
    dm = datamodule_from_config(cfg.data, cfg.paths.cache_dir)
    dm.setup("fit")
    return out, dm, next(iter(dm.train_dataloader()))


def stage1_checkpoint(path, tmp_path):
    """A stage-1 checkpoint of the small AgentFormer, as training writes it (weights + model config)."""
    from hydra.utils import instantiate

    cfg = compose_config("train", [*SCENES, "model=agentformer_small"])
    model = instantiate(cfg.model)
    config = OmegaConf.to_container(cfg.model, resolve=True)
    file = tmp_path / "stage1.ckpt"
    state = {f"predictor.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "hyper_parameters": {"model_config": config}}, file)
    return str(file)


@pytest.mark.parametrize("option", options("model"))
def test_every_model_option_predicts_and_trains(option, tiny_data, tmp_path):
    from hydra.utils import instantiate

    out, _, batch = tiny_data
    overrides = [*SCENES, f"model={option}"]
    if option == "agentformer_dlow":
        overrides.append(f"model.predictor_ckpt={stage1_checkpoint(option, tmp_path)}")
    if option == "custom":  # names no class (docs/own_predictor.md): a built-in one stands in
        overrides.append("model._target_=models.lstm.LSTMPredictor")
    model = instantiate(compose_config("train", overrides, output_dir=out).model)
    model.eval()
    with torch.no_grad():
        pred = model(batch)
    k = model.default_num_samples
    assert pred.samples.shape == (*batch.agent_mask.shape, k, batch.fut_len, 2)
    assert torch.isfinite(pred.samples).all()
    if any(True for _ in model.parameters()):  # constant velocity has nothing to train
        model.train()
        losses = model.loss(batch)
        losses["loss"].backward()
        assert torch.isfinite(losses["loss"])
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


@pytest.mark.parametrize("option", options("attack"))
def test_every_attack_option_attacks_a_tiny_batch(option, tiny_data):
    from models.constant_velocity import ConstantVelocity
    from trainers.regimes import build_attack, with_steps

    out, dm, batch = tiny_data
    overrides = [*SCENES, f"attack={option}"]
    if option == "adaptive":  # one step and one start per candidate
        for name in ("opt_init", "opt_end", "opt_init_eot"):
            overrides += [f"attack.candidates.{name}.attack.steps=1", f"attack.candidates.{name}.restarts=1"]
    cfg = compose_config("train", overrides, output_dir=out)
    if option == "advdo_sequential":  # its batches carry H + L_p - 1 history steps
        history = cfg.data.hist_len + cfg.attack.num_frames - 1
        batch = first_batch(compose_config("train", [*overrides, f"data.hist_len={history}"]))
    attack = build_attack(cfg.attack, dm, cfg.data, cfg.paths.cache_dir)
    if hasattr(attack, "steps"):
        attack = with_steps(attack, 1, "attack.steps")
    predictor = ConstantVelocity(fut_len=batch.fut_len, num_samples=cfg.data.num_samples)
    result = attack(predictor, batch)
    assert result.batch.hist.shape == batch.hist.shape
    assert torch.isfinite(result.batch.hist).all()
    if option != "none":
        assert bool(result.attacked.any())


def first_batch(cfg):
    from data.datamodule import datamodule_from_config

    dm = datamodule_from_config(cfg.data, None)
    dm.setup("fit")
    return next(iter(dm.train_dataloader()))


@pytest.mark.parametrize("option", options("regime"))
def test_every_regime_option_gives_a_training_loss(option, tiny_data):
    from models.lstm import LSTMPredictor
    from trainers.regimes import build_regime

    out, dm, batch = tiny_data
    overrides = [*SCENES, f"regime={option}", "regime.val_attacks=[]", "regime.selection=clean"]
    if option == "adversarial":
        overrides += ["attack=advdo_opt_init", "regime.attack_steps=1"]
    cfg = compose_config("train", overrides, output_dir=out)
    regime = build_regime(cfg, dm)
    predictor = LSTMPredictor(fut_len=batch.fut_len, num_samples=cfg.data.num_samples)
    predictor.train()
    losses, _ = regime.losses(predictor, batch, (0, 0, 0))
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"])
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in predictor.parameters())


def test_the_resume_checkpoint_is_where_last_checkpoint_says(tmp_path):
    """train.py's SIGTERM message, robust_grid and table_c find a run's resume checkpoint through
    `last_checkpoint`; it must name the file the default callbacks write."""
    from models.checkpoint import last_checkpoint

    cfg = compose_config("train", [], output_dir=tmp_path)
    callback = OmegaConf.to_container(cfg.callbacks.last_checkpoint, resolve=True)
    written = f"{callback['dirpath']}/{callback['filename']}.ckpt"
    assert written == str(last_checkpoint(tmp_path))
