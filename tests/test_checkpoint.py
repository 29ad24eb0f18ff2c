"""Checkpoints are loaded safely and fail clearly (`models.checkpoint`): a malicious file is refused by
every entry point without running its payload, and a missing, damaged or mismatched file gives one line
naming the file, the config key it came from and what was expected."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from benchmarks.planning import evaluate as planning_evaluate
from benchmarks.planning import main as planning_main
from benchmarks.table_c import evaluate_job
from benchmarks.table_c import main as table_c_main
from benchmarks.transfer import main as transfer_main
from benchmarks.transfer import transfer
from eval import evaluate
from eval import main as eval_main
from models.checkpoint import SAFE_GLOBALS, CheckpointError, CheckpointNotFoundError, load_checkpoint
from models.lstm import LSTMPredictor
from tests.helpers import CONF, compose_config
from train import main as train_main
from train import train
from trainers.module import SafeCheckpointIO, load_predictor
from trainers.release import main as release_main

REPO = CONF.parent
TRAIN = ["regime=benign", "data.num_train=16", "data.num_val=8", "data.num_test=8", "data.batch_size=8"]
TRAIN += ["logger=none", "robustness.attacks=[]", "trainer.max_epochs=1"]
EVAL = ["data.num_test=8", "attacks=[none]", "eval.figures=0", "eval.progress=false", "logger=none"]


class Payload:
    """Pickles as a call of exec that writes `marker`: what a malicious checkpoint does when unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def lstm_config(**changes) -> dict:
    """The resolved model config of `model=lstm` on the generator (what train.py stores)."""
    cfg = compose_config("train", ["model=lstm"])
    return {**OmegaConf.to_container(cfg.model, resolve=True), **changes}


def write_release(path: Path, config: dict | None = None, weights_of: dict | None = None) -> Path:
    """A checkpoint in the release layout: `predictor.*` weights (of `weights_of`, default `config`) and,
    unless config is None, the model config."""
    model = instantiate(weights_of or config or lstm_config())
    ckpt: dict = {"state_dict": {f"predictor.{k}": v for k, v in model.state_dict().items()}}
    if config is not None:
        ckpt["hyper_parameters"] = {"model_config": config}
    torch.save(ckpt, path)
    return path


def write_malicious(kind: str, path: Path, marker: Path) -> Path:
    """`pickle`: a torch.save checkpoint with a payload among its hyperparameters; `raw_pickle`: a bare
    pickle of the payload; `config`: plain data, but its stored model config names exec for Hydra."""
    if kind == "pickle":
        ckpt = {
            "state_dict": {"predictor.w": torch.zeros(1)},
            "hyper_parameters": {"model_config": lstm_config(), "extra": Payload(marker)},
        }
        torch.save(ckpt, path)
    elif kind == "raw_pickle":
        path.write_bytes(pickle.dumps({"state_dict": Payload(marker)}, protocol=2))
    else:
        config = {"_target_": "builtins.exec", "_args_": [f"open({str(marker)!r}, 'w').write('pwned')"]}
        torch.save(
            {"state_dict": {"predictor.w": torch.zeros(1)}, "hyper_parameters": {"model_config": config}},
            path,
        )
    return path


def write_job(root: Path, ckpt: Path) -> Path:
    """A benchmarks.table_c multirun job dir whose checkpoints/last.ckpt is `ckpt`'s content."""
    job = root / "0"
    (job / ".hydra").mkdir(parents=True)
    (job / "checkpoints").mkdir()
    OmegaConf.save(compose_config("train", TRAIN, output_dir=job), job / ".hydra" / "config.yaml")
    (job / "checkpoints" / "last.ckpt").write_bytes(ckpt.read_bytes())
    return job


# entry point -> (how a checkpoint path reaches it, the key its errors name)
ENTRY_POINTS = {
    "eval.py ckpt_path": "ckpt_path=",
    "train.py ckpt_path (resume)": "ckpt_path=",
    "train.py ckpt_path train=false": "ckpt_path=",
    "train.py init_ckpt": "init_ckpt=",
    "train.py model.predictor_ckpt": "model.predictor_ckpt=",
    "train.py model.predictor_ckpt + model.predictor": "model.predictor_ckpt=",
    "benchmarks.table_c": "(multirun job 0)",
    "benchmarks.transfer --ckpts": "--ckpts=",
    "benchmarks.planning ckpt_path": "ckpt_path=",
}


def load_through(entry: str, path: Path, tmp_path: Path, *extra: str) -> None:
    """Give the checkpoint `path` to `entry` the way a user would, with config overrides `extra`."""
    out = tmp_path / "out"
    if entry == "eval.py ckpt_path":
        evaluate(compose_config("eval", [*EVAL, f"ckpt_path={path}", *extra], output_dir=out))
    elif entry == "train.py ckpt_path (resume)":
        train(compose_config("train", [*TRAIN, f"ckpt_path={path}", *extra], output_dir=out))
    elif entry == "train.py ckpt_path train=false":
        train(compose_config("train", [*TRAIN, "train=false", f"ckpt_path={path}", *extra], output_dir=out))
    elif entry == "train.py init_ckpt":
        train(compose_config("train", [*TRAIN, f"init_ckpt={path}", *extra], output_dir=out))
    elif entry == "train.py model.predictor_ckpt":
        dlow = ["model=agentformer_dlow", f"model.predictor_ckpt={path}", *extra]
        train(compose_config("train", [*TRAIN, *dlow], output_dir=out))
    elif entry == "train.py model.predictor_ckpt + model.predictor":  # the stage-1 architecture given
        dlow = ["model=agentformer_dlow", f"model.predictor_ckpt={path}", "model.predictor={d_model:16}"]
        train(compose_config("train", [*TRAIN, *dlow, *extra], output_dir=out))
    elif entry == "benchmarks.table_c":
        evaluate_job(write_job(tmp_path / "multirun", path), ["none"], None, 1)
    elif entry == "benchmarks.transfer --ckpts":
        transfer(compose_config("eval", [*EVAL, *extra], output_dir=out), [str(path)], "none")
    elif entry == "benchmarks.planning ckpt_path":
        overrides = ["data=synthetic", "data.num_test=8", "num_scenes=1", "attacks=[none]", "logger=none"]
        planning_evaluate(
            compose_config("planning", [*overrides, f"ckpt_path={path}", *extra], output_dir=out)
        )
    else:
        raise AssertionError(entry)


def assert_one_line(err: pytest.ExceptionInfo, path: Path, key: str, *words: str) -> str:
    """One line naming the file (table_c: the job's copy of it), `key` and what was expected."""
    message = str(err.value)
    if key == ENTRY_POINTS["benchmarks.table_c"]:
        path = Path(err.value.path)
        assert path.parts[-4:] == ("multirun", "0", "checkpoints", "last.ckpt"), path
    assert "\n" not in message and str(path) in message and key in message, message
    assert "expected" in message, message
    for word in words:
        assert word in message, (word, message)
    return message


@pytest.mark.parametrize("kind", ["pickle", "raw_pickle", "config"])
@pytest.mark.parametrize("entry", list(ENTRY_POINTS))
def test_malicious_checkpoint_is_refused_by_every_entry_point(entry, kind, tmp_path):
    marker = tmp_path / "PWNED"
    path = write_malicious(kind, tmp_path / "evil.ckpt", marker)
    with pytest.raises(CheckpointError) as err:
        load_through(entry, path, tmp_path)
    assert not marker.exists(), f"{entry} ran the payload of a {kind} checkpoint"
    words = ["builtins.exec", "not a Predictor class"] if kind == "config" else ["refused", "exec"]
    assert_one_line(err, path, ENTRY_POINTS[entry], *words)


def test_lightning_reads_checkpoints_through_the_safe_loader(tmp_path):
    """Resume and the best checkpoint's test pass through SafeCheckpointIO, whatever weights_only
    Lightning is given."""
    marker = tmp_path / "PWNED"
    path = write_malicious("pickle", tmp_path / "evil.ckpt", marker)
    with pytest.raises(CheckpointError, match="refused"):
        SafeCheckpointIO().load_checkpoint(path, weights_only=False)
    assert not marker.exists()
    _, objects = train(
        compose_config("train", [*TRAIN, "train=false", "test=false"], output_dir=tmp_path / "r")
    )
    assert isinstance(objects["trainer"].strategy.checkpoint_io, SafeCheckpointIO)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """checkpoints/last.ckpt of a one-epoch LSTM run on the generator (what train.py writes today)."""
    out = tmp_path_factory.mktemp("trained")
    train(compose_config("train", [*TRAIN, "test=false"], output_dir=out))
    return out / "checkpoints" / "last.ckpt"


def test_training_checkpoints_are_plain_data_and_resume_safely(trained, tmp_path):
    """A training checkpoint needs no allowlisted type (weights_only=True alone loads it), and resuming
    from it with ckpt_path continues the run."""
    assert SAFE_GLOBALS == ()
    ckpt = torch.load(trained, map_location="cpu", weights_only=True)
    assert {"optimizer_states", "loops", "callbacks", "hyper_parameters"} <= set(ckpt)
    resumed = [*TRAIN, "trainer.max_epochs=2", "test=false", f"ckpt_path={trained}"]
    _, objects = train(compose_config("train", resumed, output_dir=tmp_path))
    assert objects["trainer"].current_epoch == 2


def test_missing_file(tmp_path):
    path = tmp_path / "nope.ckpt"
    for entry in ("eval.py ckpt_path", "train.py init_ckpt", "train.py model.predictor_ckpt"):
        with pytest.raises(CheckpointNotFoundError) as err:
            load_through(entry, path, tmp_path)
        assert isinstance(err.value, FileNotFoundError)
        assert_one_line(err, path, ENTRY_POINTS[entry], "no such file")


def test_truncated_file(tmp_path):
    data = (REPO / "pretrained" / "lstm_nuscenes.ckpt").read_bytes()
    path = tmp_path / "truncated.ckpt"
    path.write_bytes(data[: len(data) // 2])
    for entry in ("eval.py ckpt_path", "train.py ckpt_path (resume)", "benchmarks.transfer --ckpts"):
        with pytest.raises(CheckpointError) as err:
            load_through(entry, path, tmp_path)
        assert_one_line(err, path, ENTRY_POINTS[entry], "not a readable PyTorch checkpoint", "truncated")


def test_random_bytes(tmp_path):
    path = tmp_path / "random.ckpt"
    path.write_bytes(bytes(range(256)) * 8)
    for entry in ("eval.py ckpt_path", "train.py ckpt_path train=false", "benchmarks.table_c"):
        with pytest.raises(CheckpointError) as err:
            load_through(entry, path, tmp_path / entry.split()[0])
        assert_one_line(err, path, ENTRY_POINTS[entry], "not a PyTorch checkpoint", "binary data")


def test_json_file(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"test/minADE_5": 1.0}))
    for entry in ("eval.py ckpt_path", "train.py init_ckpt", "benchmarks.planning ckpt_path"):
        with pytest.raises(CheckpointError) as err:
            load_through(entry, path, tmp_path)
        assert_one_line(err, path, ENTRY_POINTS[entry], "JSON file")


def test_checkpoint_of_another_model(trained, tmp_path):
    lstm = write_release(tmp_path / "lstm.ckpt", lstm_config())
    cases = [
        (
            "train.py init_ckpt",
            lstm,
            ["model=agentformer_small"],
            "does not match the configured model (AgentFormer)",
        ),
        ("train.py ckpt_path (resume)", trained, ["model=agentformer_small"], "models.lstm.LSTMPredictor"),
        ("train.py model.predictor_ckpt", lstm, [], "holds a models.lstm.LSTMPredictor model"),
    ]
    # a file whose weights are not those of the model config it stores
    other = write_release(tmp_path / "other.ckpt", lstm_config(hidden=8), weights_of=lstm_config())
    cases.append(("eval.py ckpt_path", other, [], "does not match its own model config"))
    for entry, path, extra, words in cases:
        with pytest.raises(CheckpointError) as err:
            load_through(entry, path, tmp_path, *extra)
        assert_one_line(err, path, ENTRY_POINTS[entry], words)


def test_checkpoint_of_another_horizon(trained, tmp_path):
    lstm = write_release(tmp_path / "lstm.ckpt", lstm_config())
    for entry, path in (
        ("eval.py ckpt_path", lstm),
        ("train.py ckpt_path train=false", lstm),
        ("train.py init_ckpt", lstm),
        ("train.py ckpt_path (resume)", trained),
    ):
        with pytest.raises(CheckpointError) as err:
            load_through(entry, path, tmp_path, "data.fut_len=6")
        assert_one_line(err, path, ENTRY_POINTS[entry], "trained with fut_len=12, but data.fut_len=6")


def test_checkpoint_without_model_config(tmp_path):
    path = write_release(tmp_path / "weights.ckpt", config=None, weights_of=lstm_config())
    for entry in (
        "eval.py ckpt_path",
        "train.py ckpt_path train=false",
        "train.py model.predictor_ckpt",
        "benchmarks.transfer --ckpts",
    ):
        with pytest.raises(CheckpointError) as err:
            load_through(entry, path, tmp_path)
        assert_one_line(err, path, ENTRY_POINTS[entry], "stores no model config")


def test_release_is_not_a_resumable_checkpoint(tmp_path):
    path = write_release(tmp_path / "release.ckpt", lstm_config())
    with pytest.raises(CheckpointError) as err:
        load_through("train.py ckpt_path (resume)", path, tmp_path)
    assert_one_line(err, path, "ckpt_path=", "no training state to resume", "init_ckpt")


class OwnLSTM(LSTMPredictor):
    """A predictor class outside models/ (docs/own_predictor.md)."""


def test_own_predictor_class_outside_models_loads(tmp_path):
    """A stored `_target_` may be any Predictor class, not only one of models/."""
    path = write_release(tmp_path / "own.ckpt", lstm_config(_target_=f"{__name__}.OwnLSTM"))
    predictor, _ = load_predictor(path)
    assert type(predictor).__name__ == "OwnLSTM"
    for target in ("tests.test_checkpoint.lstm_config", "no_such_module.Model"):
        with pytest.raises(CheckpointError, match="not a Predictor class|does not import"):
            load_predictor(
                write_release(tmp_path / "bad.ckpt", {**lstm_config(), "_target_": target}, lstm_config())
            )


def test_load_checkpoint_names_a_directory_and_a_non_dict(tmp_path):
    with pytest.raises(CheckpointError, match="is not a file"):
        load_checkpoint(tmp_path, key="ckpt_path")
    torch.save(torch.ones(2), tmp_path / "tensor.ckpt")
    with pytest.raises(CheckpointError, match="holds a Tensor, not a checkpoint dict"):
        load_checkpoint(tmp_path / "tensor.ckpt", key="ckpt_path")


def test_eval_cli_prints_one_line_and_exits_1(tmp_path):
    """What a user sees for `python eval.py ckpt_path=nope.ckpt`: one line on stderr, exit status 1."""
    path = tmp_path / "nope.ckpt"
    proc = subprocess.run(
        [sys.executable, "eval.py", f"ckpt_path={path}", f"hydra.run.dir={tmp_path / 'run'}", *EVAL],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        f"error: ckpt_path={str(path)!r}: no such file; expected a checkpoint written by train.py "
        "(<run>/checkpoints/*.ckpt) or a release in pretrained/"
    )


MAINS = {  # command line of each entry point's main(), {path}: the checkpoint, {run}: an output dir
    "eval.py": (eval_main, ["eval.py", "ckpt_path={path}", "hydra.run.dir={run}", *EVAL]),
    "train.py resume": (train_main, ["train.py", "ckpt_path={path}", "hydra.run.dir={run}", *TRAIN]),
    "train.py init_ckpt": (train_main, ["train.py", "init_ckpt={path}", "hydra.run.dir={run}", *TRAIN]),
    "benchmarks.planning": (
        planning_main,
        [
            "planning",
            "ckpt_path={path}",
            "hydra.run.dir={run}",
            "data=synthetic",
            "attacks=[none]",
            "logger=none",
        ],
    ),
    "benchmarks.transfer": (
        transfer_main,
        ["transfer", *EVAL, "--ckpts", "{path}", "--attack", "none", "--out", "{run}"],
    ),
    "benchmarks.table_c": (
        table_c_main,
        ["table_c", "{multirun}", "--attacks", "none", "--max-batches", "1"],
    ),
    "trainers.release": (
        release_main,
        ["release", "{path}", "{run}/out.ckpt", "--command", "python train.py"],
    ),
}


@pytest.mark.parametrize("name", list(MAINS))
def test_entry_point_mains_exit_with_one_line(name, tmp_path, monkeypatch):
    """Each command line ends a bad checkpoint with `error: <one line naming the file>` (SystemExit, which
    Python prints without a traceback, exit status 1), and never runs a payload."""
    marker = tmp_path / "PWNED"
    path = write_malicious("pickle", tmp_path / "evil.ckpt", marker)
    main, argv = MAINS[name]
    multirun = tmp_path / "multirun"
    if name == "benchmarks.table_c":
        path = write_job(multirun, path) / "checkpoints" / "last.ckpt"
    argv = [a.format(path=path, run=tmp_path / "run", multirun=multirun) for a in argv]
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.setenv("HYDRA_MAIN_MODULE", "__main__")  # Hydra finds conf/ beside the script, as when run
    with pytest.raises(SystemExit) as exit_info:
        main()
    message = exit_info.value.code
    assert isinstance(message, str) and message.startswith("error: ") and "\n" not in message, message
    assert str(path) in message and "refused" in message, message
    assert not marker.exists()
