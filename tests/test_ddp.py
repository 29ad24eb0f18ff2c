"""DDP smoke test: `python train.py trainer=ddp` with 2 CPU processes (gloo) for every regime.

Lightning's DDP launcher re-runs the command line for rank 1, so this must be a real `train.py` process,
not an in-process `train(cfg)` call. The three regimes run concurrently to keep the test short.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REGIMES = {
    "benign": [],
    # bucketed training batches: the bucket sampler must take Lightning's DistributedSampler (it crashed)
    "adversarial": ["regime.attack_steps=1", "regime.clean_weight=0.5", "data.bucket_by_agents=true"],
    "augment": ["regime.augmenter.steps=1"],
}
TINY = [
    "trainer=ddp",
    "data.num_train=16",
    "data.num_val=8",
    "data.num_test=8",
    "data.batch_size=4",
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


@pytest.mark.slow
def test_ddp_two_cpu_processes_every_regime(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    runs = {}
    for regime, extra in REGIMES.items():
        out = tmp_path / regime
        cmd = [
            sys.executable,
            "train.py",
            f"regime={regime}",
            *TINY,
            *extra,
            f"hydra.run.dir={out}",
            f"paths.cache_dir={tmp_path / 'cache' / regime}",
        ]
        log = (tmp_path / f"{regime}.log").open("w")
        runs[regime] = (out, subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT))
    for regime, (out, proc) in runs.items():
        assert proc.wait(timeout=240) == 0, (tmp_path / f"{regime}.log").read_text()[-3000:]
        metrics = json.loads((out / "metrics.json").read_text())
        assert (out / "train_ddp_process_1.log").is_file()  # rank 1 ran, in the same run dir
        assert not list(out.glob("**/train_ddp_process_1/metrics.json"))
        for key in ("val/minADE_5", "test/minADE_5", "val_adv/advdo_opt_init/minADE_5"):
            assert key in metrics, (regime, key)
        if regime != "benign":
            assert any(k.startswith(f"train_{regime}/") for k in metrics), regime
