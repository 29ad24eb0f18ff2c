"""Optuna sweep smoke test: `python train.py -m hparams_search=optuna` with 2 tiny trials."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
METRIC = "val/selection_minADE_5"  # the default objective: the selection criterion


@pytest.mark.slow
def test_two_trial_optuna_sweep_writes_results_and_summary(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper", reason="needs the sweep extra")
    sweep = tmp_path / "sweep"
    cmd = [
        sys.executable,
        "train.py",
        "-m",
        "hparams_search=optuna",
        "hydra.sweeper.n_trials=2",
        f"hydra.sweep.dir={sweep}",
        f"paths.cache_dir={tmp_path / 'cache'}",
        "data.num_train=16",
        "data.num_val=8",
        "data.num_test=8",
        "data.batch_size=8",
        "trainer.max_epochs=1",
        "trainer.num_sanity_val_steps=0",
        "model.hidden=8",
        "model.latent=2",
        "regime.val_attacks=[advdo_opt_init]",
        "regime.val_attack_steps=1",
        "robustness.attacks=[]",
        "logger=none",
        "callbacks=none",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir() and p.name.isdigit())
    assert [p.name for p in jobs] == ["0", "1"]  # one dir per trial
    values = []
    for job in jobs:
        metrics = json.loads((job / "metrics.json").read_text())
        values.append(metrics[METRIC])
        overrides = OmegaConf.load(job / ".hydra" / "overrides.yaml")
        swept = {o.split("=")[0] for o in overrides}
        assert {"regime.clean_weight", "regime.attack_steps", "attack.beta", "optim.lr"} <= swept
        config = OmegaConf.load(job / ".hydra" / "config.yaml")
        assert config.regime._target_.endswith("Adversarial")
    best = OmegaConf.load(sweep / "optimization_results.yaml")
    assert best.best_value == pytest.approx(min(values))
    summary = json.loads((sweep / "sweep_summary.json").read_text())
    assert [row[METRIC] for row in summary] == pytest.approx(values)
    assert (sweep / "sweep_summary.md").read_text().count("\n") == 4


def compose_sweep(*overrides: str):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "conf"), version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=True)


def guard(cfg) -> None:
    from train import check_sweep

    g = cfg.hydra.callbacks.sweep_guard
    check_sweep(cfg, g.option, g.regime, g.attack)


@pytest.mark.parametrize(
    ("experiment", "option"),
    [
        ("rob_ours", "optuna"),
        ("rob_search", "optuna_search"),
        ("aug_advdo", "optuna_augment"),
        ("benign", "optuna_benign"),
    ],
)
def test_each_regime_has_a_sweep_that_fits_it(experiment, option):
    cfg = compose_sweep(f"experiment={experiment}", f"hparams_search={option}")
    guard(cfg)
    label = OmegaConf.select(cfg, "label")
    assert cfg.hydra.sweeper.study_name == label


@pytest.mark.parametrize(
    ("experiment", "option", "message"),
    [
        ("benign", "optuna", "sweeps Adversarial training, but Benign"),  # used to train adversarially
        ("aug_advdo", "optuna", "sweeps Adversarial training, but Aug-AdvDO"),
        ("rob_search", "optuna", "training attack advdo.advdo.AdvDO"),  # used to fail every trial on beta
        ("rob_ours", "optuna_benign", "sweeps Benign training, but Rob-ours"),
    ],
)
def test_a_sweep_for_another_regime_is_refused(experiment, option, message):
    cfg = compose_sweep(f"experiment={experiment}", f"hparams_search={option}")
    with pytest.raises(ValueError, match=message):
        guard(cfg)


def test_a_swept_key_the_run_lacks_is_refused():
    from omegaconf import open_dict

    cfg = compose_sweep("hparams_search=optuna")
    with open_dict(cfg):
        cfg.hydra.sweeper.params["regime.no_such_knob"] = "interval(0, 1)"
    with pytest.raises(ValueError, match="regime.no_such_knob"):
        guard(cfg)


def test_attack_steps_space_is_one_to_nine():
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper", reason="needs the sweep extra")
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra_plugins.hydra_optuna_sweeper._impl import create_optuna_distribution_from_override

    cfg = compose_sweep("hparams_search=optuna")
    spec = cfg.hydra.sweeper.params["regime.attack_steps"]
    (override,) = OverridesParser.create().parse_overrides([f"regime.attack_steps={spec}"])
    dist = create_optuna_distribution_from_override(override)
    assert (dist.low, dist.high) == (1, 9)


@pytest.mark.slow
def test_sweep_guard_runs_before_any_trial(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_optuna_sweeper", reason="needs the sweep extra")
    sweep = tmp_path / "sweep"
    cmd = [sys.executable, "train.py", "-m", "experiment=benign", "hparams_search=optuna"]
    cmd += [f"hydra.sweep.dir={sweep}", f"paths.cache_dir={tmp_path / 'cache'}", "logger=none"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "sweeps Adversarial training, but Benign" in proc.stderr
    assert not any(p.is_dir() and p.name.isdigit() for p in sweep.glob("*"))  # no trial started


def test_a_swept_key_fixed_on_the_command_line_is_refused():
    """`hparams_search=... regime.clean_weight=1.0` ran n_trials identical trials (hydra.mode is MULTIRUN and
    the sweeper keeps a fixed override): refused before the first trial; a sweep expression is accepted."""
    sweep = ("experiment=rob_ours_fast", "hparams_search=optuna_clean_weight")
    with pytest.raises(ValueError, match=r"fixes \['regime.clean_weight=1.0'\]"):
        guard(compose_sweep(*sweep, "regime.clean_weight=1.0"))
    guard(compose_sweep(*sweep, "seed=1"))
    from omegaconf import open_dict

    spaced = compose_sweep(*sweep)  # compose() refuses sweep syntax: add it as the command line holds it
    with open_dict(spaced):
        spaced.hydra.overrides.task.append("regime.clean_weight=interval(0.5, 1.0)")
    guard(spaced)
