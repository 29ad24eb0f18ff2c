"""The training spine end to end: smoke runs per model, outputs, resume, test-only runs, real data."""

import json
import os
import signal

import lightning as L
import pytest
import torch

from benchmarks.table_c import best_checkpoint
from models.checkpoint import load_checkpoint
from tests.helpers import CONF, compose_config
from train import train

TRAINABLE = sorted(
    p.stem for p in (CONF / "model").glob("*.yaml") if p.stem not in {"constant_velocity", "agentformer_dlow"}
)
TINY = ["data.num_train=24", "data.num_val=8", "data.num_test=8", "data.batch_size=8", "logger=none"]
NO_ATTACKS = ["robustness.attacks=[]"]  # the post-test attack table: test_default_run_writes_outputs...
# model=custom (docs/own_predictor.md) names no class: a built-in one stands in
CUSTOM = {"custom": ["model._target_=models.lstm.LSTMPredictor"]}


@pytest.mark.parametrize("model", TRAINABLE)
def test_fast_dev_run_per_model(model, tmp_path):
    overrides = [f"model={model}", *CUSTOM.get(model, []), "regime=benign", "debug=fast_dev_run", *TINY]
    cfg = compose_config("train", overrides, output_dir=tmp_path)
    metrics, _ = train(cfg)
    assert metrics["test/minADE_5"] > 0
    assert (tmp_path / "metrics.json").is_file()


@pytest.mark.parametrize("model", ["agentformer_small", "trajectron"])
def test_fast_dev_run_adversarial_training(model, tmp_path):
    overrides = [f"model={model}", "regime.attack_steps=2", "debug=fast_dev_run", *TINY]
    metrics, _ = train(compose_config("train", overrides, output_dir=tmp_path))
    assert metrics["test/minADE_5"] > 0
    assert any(k.startswith("test_adv/") for k in metrics)


@pytest.mark.slow
def test_dlow_stage_trains_on_a_stage1_checkpoint(tmp_path):
    stage1 = compose_config(
        "train",
        [
            "model=agentformer_small",
            "regime=benign",
            "trainer.max_epochs=1",
            "test=false",
            *TINY,
            *NO_ATTACKS,
        ],
        output_dir=tmp_path / "s1",
    )
    train(stage1)
    ckpt = tmp_path / "s1" / "checkpoints" / "last.ckpt"
    dlow = compose_config(
        "train",
        [
            "model=agentformer_dlow",
            f"model.predictor_ckpt={ckpt}",
            "model.qnet_mlp=[32]",
            "debug=fast_dev_run",
            *TINY,
            *NO_ATTACKS,
        ],
        output_dir=tmp_path / "s2",
    )
    metrics, objs = train(dlow)
    assert metrics["test/minADE_5"] > 0
    module = objs["module"]
    assert module.predictor.predictor.p_z_net.in_features == 64  # small preset, read from the checkpoint
    assert not any(p.requires_grad for p in module.predictor.predictor.parameters())


@pytest.mark.slow
def test_default_run_writes_outputs_and_metric_keys(tmp_path):
    overrides = ["trainer.max_epochs=1", "data.num_train=64", "data.num_val=16", "data.num_test=16"]
    cfg = compose_config("train", overrides, output_dir=tmp_path)
    metrics, _ = train(cfg)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved == pytest.approx(metrics)
    for key in (
        "test/minADE_5",
        "test/minFDE_5",
        "test/MR_5",
        "test/ORR_5",
        "test/MR_steps_5",
        "test/ORR_steps_5",
        "val/minADE_5",
    ):
        assert key in saved, key
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    table = json.loads((tmp_path / "robustness.json").read_text())  # the default post-test attacks
    assert set(table) == {"none", "search", "advdo_opt_init"}
    assert table["advdo_opt_init"]["minADE_5"] > table["none"]["minADE_5"]


@pytest.mark.slow
def test_resume_from_last_checkpoint_continues_training(tmp_path):
    common = ["data.num_train=32", "data.num_val=8", "data.num_test=8", "data.batch_size=16", "logger=none"]
    first = compose_config("train", ["trainer.max_epochs=1", *common], output_dir=tmp_path / "a")
    _, objs = train(first)
    steps_after_first = objs["trainer"].global_step
    last = tmp_path / "a" / "checkpoints" / "last.ckpt"
    resumed = compose_config(
        "train", ["trainer.max_epochs=2", f"ckpt_path={last}", *common], output_dir=tmp_path / "b"
    )
    _, objs = train(resumed)
    assert objs["trainer"].current_epoch == 2
    assert objs["trainer"].global_step == 2 * steps_after_first
    state = load_checkpoint(last)
    assert state["epoch"] == 0


def test_last_checkpoint_is_written_every_epoch_not_only_when_val_improves(tmp_path):
    """With lr = 0 the val metric never improves after epoch 0; resuming must still start at epoch 3."""
    common = ["data.num_train=16", "data.num_val=8", "data.batch_size=16", "logger=none", "regime=benign"]
    common += ["robustness.attacks=[]", "optim.lr=0.0", "test=false", "trainer.max_epochs=3"]
    _, objs = train(compose_config("train", common, output_dir=tmp_path))
    checkpoints = tmp_path / "checkpoints"
    assert objs["trainer"].checkpoint_callback.best_model_path == str(checkpoints / "epoch_000.ckpt")
    state = load_checkpoint(checkpoints / "last.ckpt")
    assert (state["epoch"], state["global_step"]) == (2, objs["trainer"].global_step)
    assert best_checkpoint(tmp_path) == checkpoints / "epoch_000.ckpt"  # Table C still finds the best


@pytest.mark.slow
def test_init_ckpt_fine_tunes_from_weights_with_a_fresh_schedule(tmp_path):
    common = ["data.num_train=32", "data.num_val=8", "data.num_test=8", "data.batch_size=16", "logger=none"]
    common += ["regime=benign", "robustness.attacks=[]"]
    _, objs = train(compose_config("train", ["trainer.max_epochs=1", *common], output_dir=tmp_path / "a"))
    trained = {k: v.clone() for k, v in objs["module"].predictor.state_dict().items()}
    last = tmp_path / "a" / "checkpoints" / "last.ckpt"
    tuned = compose_config(
        "train",
        ["trainer.max_epochs=1", f"init_ckpt={last}", "train=false", *common],
        output_dir=tmp_path / "b",
    )
    _, objs = train(tuned)
    state = objs["module"].predictor.state_dict()
    assert all(torch.equal(state[k], v) for k, v in trained.items())
    fresh = compose_config("train", ["train=false", *common], output_dir=tmp_path / "c")
    _, objs = train(fresh)
    assert not all(torch.equal(objs["module"].predictor.state_dict()[k], v) for k, v in trained.items())
    _, objs = train(
        compose_config(
            "train", ["trainer.max_epochs=1", f"init_ckpt={last}", *common], output_dir=tmp_path / "d"
        )
    )
    assert objs["trainer"].current_epoch == 1  # one fresh epoch, not a resumed run


def test_init_ckpt_errors_name_the_key(tmp_path):
    common = ["data.num_train=16", "data.num_val=8", "data.num_test=8", "logger=none", "regime=benign"]
    with pytest.raises(FileNotFoundError, match="init_ckpt="):
        train(compose_config("train", ["init_ckpt=/no/such.ckpt", *common], output_dir=tmp_path / "a"))
    _, _ = train(
        compose_config(
            "train", ["trainer.max_epochs=1", "robustness.attacks=[]", *common], output_dir=tmp_path / "b"
        )
    )
    other = ["model=agentformer_small", f"init_ckpt={tmp_path / 'b' / 'checkpoints' / 'last.ckpt'}", *common]
    with pytest.raises(ValueError, match="init_ckpt=.*does not match"):
        train(compose_config("train", other, output_dir=tmp_path / "c"))


def test_constant_velocity_test_only_and_refuses_training(tmp_path):
    cfg = compose_config("train", ["model=constant_velocity", "train=false", *TINY], output_dir=tmp_path)
    metrics, _ = train(cfg)
    assert {"test/minADE_5", "test/ORR_5"} <= set(metrics)
    cfg = compose_config(
        "train", ["model=constant_velocity", "debug=fast_dev_run", *TINY], output_dir=tmp_path / "t"
    )
    with pytest.raises(ValueError, match="no trainable parameters; use train=false"):
        train(cfg)


@pytest.mark.slow
@pytest.mark.real_data
def test_lstm_short_train_on_nuscenes_beats_constant_velocity(data_root, tmp_path):
    data = [
        "data=nuscenes",
        f"data.root={data_root}",
        "data.test_split=val",
        "regime=benign",
        "robustness.attacks=[]",
        "logger=none",
        "callbacks=none",
    ]
    cv = compose_config(
        "train", ["model=constant_velocity", "train=false", *data], output_dir=tmp_path / "cv"
    )
    cv_metrics, _ = train(cv)
    assert cv_metrics["test/minADE_5"] == pytest.approx(4.795, abs=0.01)  # reference-notes §7 cross-check
    lstm = compose_config(
        "train",
        [
            "model=lstm",
            "trainer.max_epochs=1",
            "data.max_train_records=3000",
            "+trainer.limit_val_batches=0",
            *data,
        ],
        output_dir=tmp_path / "lstm",
    )
    lstm_metrics, _ = train(lstm)
    assert lstm_metrics["test/minADE_5"] < cv_metrics["test/minADE_5"]
    assert lstm_metrics["test/minFDE_5"] < cv_metrics["test/minFDE_5"]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("robustness.attacks=[none,opt_initt]", r"unknown attack 'opt_initt' \(robustness.attacks\)"),
        ("robustness.steps=-1", "robustness.steps must be an integer >= 0"),
    ],
)
def test_end_of_run_attacks_are_checked_before_fitting(override, message, tmp_path):
    cfg = compose_config("train", ["regime=benign", override, *TINY], output_dir=tmp_path)
    with pytest.raises(ValueError, match=message):
        train(cfg)
    assert not (tmp_path / "checkpoints").exists()  # refused before any training


def test_test_only_run_rebuilds_the_checkpoints_model(tmp_path):
    """train=false with a checkpoint of another model than the `model` group (used to be a raw
    state-dict RuntimeError): the predictor comes from the checkpoint's config, as in eval.py."""
    from models.lstm import LSTMPredictor
    from trainers.module import load_predictor

    ckpt = CONF.parent / "pretrained" / "lstm_nuscenes.ckpt"
    overrides = [
        "model=constant_velocity",
        "train=false",
        f"ckpt_path={ckpt}",
        "robustness.attacks=[]",
        *TINY,
    ]
    metrics, objects = train(compose_config("train", ["regime=benign", *overrides], output_dir=tmp_path))
    predictor = objects["module"].predictor
    assert isinstance(predictor, LSTMPredictor) and metrics["test/minADE_5"] > 0
    released, _ = load_predictor(ckpt)
    for name, value in released.state_dict().items():
        assert torch.equal(predictor.state_dict()[name], value)


@pytest.mark.real_data
def test_augmentation_without_vehicles_is_refused(data_root, tmp_path):
    cfg = compose_config(
        "train", ["experiment=aug_advdo", "data=eth_ucy", f"data.root={data_root}", "logger=none"], tmp_path
    )
    with pytest.raises(
        ValueError, match="regime=augment augments vehicles only, but the train split of data=eth_ucy"
    ):
        train(cfg)


class SigtermAtBatch(L.Callback):
    """Sends this process a real SIGTERM during the second training batch, as a scheduler would."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if batch_idx == 1:
            os.kill(os.getpid(), signal.SIGTERM)


def test_training_stopped_by_sigterm_exits_with_an_error(tmp_path):
    """Lightning ends such a fit with exit status 0; a stopped run must not look finished."""
    overrides = ["regime=benign", "trainer.max_epochs=2", *TINY, *NO_ATTACKS, "test=false"]
    overrides.append("+callbacks.sigterm._target_=tests.test_train.SigtermAtBatch")
    with pytest.raises(SystemExit) as stopped:
        train(compose_config("train", overrides, output_dir=tmp_path))
    assert stopped.value.code not in (None, 0)
    assert "stopped by SIGTERM (no epoch had finished)" in str(stopped.value.code)
    assert not (tmp_path / "metrics.json").exists()


def test_progress_is_logged_when_the_output_is_not_a_terminal(tmp_path, caplog):
    """Under nohup or the grid (job.log) the progress bar draws nothing until the epoch ends; the
    log_progress callback must say where the epoch is (pytest's captured stderr is not a terminal)."""
    overrides = [*TINY, *NO_ATTACKS, "trainer.max_epochs=1", "test=false"]
    overrides.append("callbacks.log_progress.interval_s=0")
    with caplog.at_level("INFO", logger="trainers.progress"):
        train(compose_config("train", overrides, output_dir=tmp_path))
    lines = [r.getMessage() for r in caplog.records if r.name == "trainers.progress"]
    assert len(lines) == 4  # 24 records in batches of 8, then the epoch's end
    for line, batch in zip(
        lines, ("batch 1/3 (33 %)", "batch 2/3 (67 %)", "batch 3/3 (100 %)"), strict=False
    ):
        assert line.startswith(f"epoch 1/1: {batch}, ") and "min left in the epoch, train/loss " in line
    assert "~0.0 min left" in lines[2] and lines[3].startswith("epoch 1/1 done in")


def test_progress_line_estimates_the_rest_of_the_epoch_at_the_same_pace():
    from types import SimpleNamespace

    from trainers.progress import LogProgress

    trainer = SimpleNamespace(num_training_batches=10, current_epoch=1, max_epochs=3)
    line = LogProgress.line(trainer, done=4, elapsed=120.0, outputs={"loss": torch.tensor(2.5)})
    assert line == "epoch 2/3: batch 4/10 (40 %), 2.0 min, ~3.0 min left in the epoch, train/loss 2.500"
