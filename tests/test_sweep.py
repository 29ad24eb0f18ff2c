"""Optuna sweep smoke test: `python train.py -m hparams_search=optuna` with 2 tiny trials."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
METRIC = "val_adv/advdo_opt_init/minADE_5"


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
