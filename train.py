"""Train (and test) a trajectory predictor: `python train.py [group=option ...] [key=value ...]`.

A thin Hydra wrapper around `train(cfg)`, which tests import and call with composed configs. The
training regime (`regime=benign|adversarial|augment`, with the `attack` group for adversarial training)
is built by `trainers.regimes.build_regime`. After testing, the test split is evaluated under the
`robustness.attacks` at full strength (`trainers.robustness`) and the clean-vs-attacked table is printed
and written to robustness.md / robustness.json. `main` returns `optimized_metric` for sweepers.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from hydra.experimental.callback import Callback
from hydra.utils import get_class, instantiate
from lightning.pytorch.callbacks import LearningRateMonitor
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf, open_dict

from data.datamodule import TrajectoryDataModule, datamodule_from_config
from models.checkpoint import (
    CheckpointError,
    check_model_config,
    exit_on_checkpoint_error,
    instantiate_predictor,
    last_checkpoint,
    load_checkpoint,
    load_weights,
    predictor_state,
    stored_model_config,
)
from trainers.module import SafeCheckpointIO, TrajectoryModule, check_checkpoint_data
from trainers.regimes import Regime, attack_config, build_attacks, build_regime, with_steps
from trainers.robustness import evaluate_attacks, format_table, report

log = logging.getLogger(__name__)


def build_module(cfg: DictConfig, datamodule: TrajectoryDataModule | None = None) -> TrajectoryModule:
    """The module; `datamodule` supplies the training split's statistics when a `search` attack needs them."""
    optim = cfg.optim
    return TrajectoryModule(
        predictor=instantiate_predictor(cfg.model),
        num_samples=cfg.data.num_samples,
        optimizer=instantiate(optim.optimizer),
        scheduler=instantiate(optim.scheduler) if optim.get("scheduler") else None,
        scheduler_interval=optim.get("interval", "epoch"),
        lr=optim.lr,
        model_config=OmegaConf.to_container(cfg.model, resolve=True),
        regime=build_regime(cfg, datamodule) if cfg.get("regime") is not None else None,
        train_rotation_deg=cfg.data.get("train_rotation_deg"),
    )


def init_weights(
    module: TrajectoryModule, path: str, key: str = "init_ckpt", data_cfg: DictConfig | None = None
) -> None:
    """Start from the predictor weights of a checkpoint (fine-tuning): optimiser, schedule and epoch count
    start afresh, unlike resuming with ckpt_path. The architectures (and, given `data_cfg`, the history /
    future lengths) must match; CheckpointError naming the config key `key` otherwise."""
    ckpt = load_checkpoint(path, key=key)
    hparams = ckpt.get("hyper_parameters")
    stored = hparams.get("model_config") if isinstance(hparams, dict) else None
    if stored is not None:  # optional here (weights are what counts), but then a predictor's, of this data
        stored = check_model_config(stored, path, key)
        if data_cfg is not None:
            check_checkpoint_data(stored, data_cfg, path, key)
    load_weights(module.predictor, predictor_state(ckpt, path, key), path, key)
    log.info("initialised %s from %s", type(module.predictor).__name__, path)


def resume_state(cfg: DictConfig, path: str) -> tuple[dict, str]:
    """Before `fit(ckpt_path=...)`: the file is a training checkpoint (safely loaded) of the configured
    data, with the optimiser and loop state that resuming restores; CheckpointError otherwise. Returns
    its predictor weights and model class, for `load_weights` to check against the built model."""
    ckpt = load_checkpoint(path, key="ckpt_path")
    stored = stored_model_config(ckpt, path, "ckpt_path")
    if not {"optimizer_states", "loops", "epoch"} <= set(ckpt):
        raise CheckpointError(
            path,
            "ckpt_path",
            "holds weights only, no training state to resume (a release, or not a Lightning checkpoint)",
            "a run's checkpoints/last.ckpt; to start from these weights use init_ckpt=..., to test them "
            "train=false",
        )
    check_checkpoint_data(stored, cfg.data, path)
    return predictor_state(ckpt, path, "ckpt_path"), stored["_target_"]


def check_robustness_config(cfg: DictConfig) -> None:
    """The end-of-run attacks (`robustness.attacks`, `robustness.steps`) exist and are valid."""
    rcfg = cfg.get("robustness") or {}
    for name in rcfg.get("attacks") or []:
        attack_config(name, cfg.data, key="robustness.attacks")
    steps = rcfg.get("steps")
    if steps is not None and (not isinstance(steps, int) or steps < 0):
        raise ValueError(f"robustness.steps must be an integer >= 0 or null, got {steps!r}")


def with_checkpoint_model(cfg: DictConfig, ckpt_path: str) -> DictConfig:
    """Test-only runs (train=false) rebuild the predictor from the checkpoint's stored model config, as
    eval.py does, so that `ckpt_path` of another model than the `model` group just works."""
    stored = stored_model_config(load_checkpoint(ckpt_path, key="ckpt_path"), ckpt_path, "ckpt_path")
    if stored == OmegaConf.to_container(cfg.model, resolve=True):
        return cfg
    check_checkpoint_data(stored, cfg.data, ckpt_path)
    log.info(
        "train=false: predictor %s from %s (the model group is ignored)", stored.get("_target_"), ckpt_path
    )
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.model = OmegaConf.create(stored)
    return cfg


def build_trainer(cfg: DictConfig) -> L.Trainer:
    callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]
    loggers = [instantiate(c) for c in (cfg.get("logger") or {}).values() if c is not None]
    if not loggers:  # nothing to monitor the learning rate into
        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    # every checkpoint Lightning reads (resume, the best checkpoint's test) goes through the safe loader
    plugins = [instantiate(p) for p in cfg.trainer.get("plugins") or []] + [SafeCheckpointIO()]
    return instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False, plugins=plugins)


def train(cfg: DictConfig) -> tuple[dict[str, float], dict[str, Any]]:
    """Fit and/or test as configured; writes metrics.json in the run dir and returns the metrics."""
    if cfg.get("seed") is not None:
        L.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    check_robustness_config(cfg)  # before fitting: a typo must not cost a whole training run
    if not cfg.train and cfg.get("ckpt_path"):
        cfg = with_checkpoint_model(cfg, cfg.ckpt_path)
    resumed = resume_state(cfg, cfg.ckpt_path) if cfg.train and cfg.get("ckpt_path") else None
    datamodule = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=cfg.get("seed") or 0)
    module = build_module(cfg, datamodule)
    if cfg.get("init_ckpt"):
        init_weights(module, cfg.init_ckpt, data_cfg=cfg.data)
    if not cfg.train and cfg.get("ckpt_path"):  # predictor weights only: Lightning and released checkpoints
        init_weights(module, cfg.ckpt_path, key="ckpt_path")
    if resumed is not None:  # Lightning restores these weights in fit; a mismatch is named here instead
        state, target = resumed
        what = f"the configured model ({type(module.predictor).__name__}; the file holds {target})"
        load_weights(module.predictor, state, cfg.ckpt_path, "ckpt_path", what=what)
    trainer = build_trainer(cfg)
    if trainer.world_size > 1:
        # parse (and cache) every split here, before `fit` starts the other DDP ranks, so that they read
        # the parse cache instead of writing it at the same time
        datamodule.setup()
    metrics: dict[str, float] = {}

    if not cfg.train and cfg.get("ckpt_path") is None and module.predictor.trainable:
        log.warning("train=false without ckpt_path: testing an untrained %s", type(module.predictor).__name__)
    if cfg.train:
        try:
            trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"), weights_only=True)
        except SIGTERMException:
            # Lightning ends a fit stopped by SIGTERM with SystemExit(None), exit status 0, so a stopped
            # run looked finished to a scheduler (and to benchmarks.robust_grid)
            last = last_checkpoint(output_dir)
            resume = f"resume with ckpt_path={last}" if last.is_file() else "no epoch had finished"
            raise SystemExit(f"error: training stopped by SIGTERM ({resume})") from None
        metrics.update(_scalars(trainer.callback_metrics))
        metrics.update(selected_val_metrics(trainer, module, datamodule))
    if cfg.get("test"):
        ckpt_path = None
        if cfg.train and trainer.checkpoint_callback is not None:
            ckpt_path = trainer.checkpoint_callback.best_model_path or None
        trainer.test(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        metrics.update(_scalars(trainer.callback_metrics))

    objects = {"module": module, "trainer": trainer, "datamodule": datamodule}
    if not trainer.is_global_zero:  # DDP: rank 0 writes the outputs
        return metrics, objects
    (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    attacks = list((cfg.get("robustness") or {}).get("attacks") or [])
    if cfg.get("test") and attacks and not cfg.trainer.get("fast_dev_run"):
        objects["robustness"] = robustness_table(cfg, module, datamodule, attacks, output_dir)
    outputs = [
        f"{p.name}{'/' if p.is_dir() else ''}" for p in sorted(output_dir.iterdir()) if p.name[0] != "."
    ]
    log.info("outputs: %s (%s)", output_dir.resolve(), ", ".join(outputs))
    print(f"Run outputs: {output_dir.resolve()} ({', '.join(outputs)})")
    return metrics, objects


def selected_val_metrics(
    trainer: L.Trainer, module: TrajectoryModule, datamodule: TrajectoryDataModule
) -> dict[str, float]:
    """The val metrics of the selected (best) checkpoint, so that `optimized_metric` and metrics.json
    describe the model that is tested and kept, not the last epoch; {} when the last epoch is the best."""
    ckpt = trainer.checkpoint_callback
    if ckpt is None or not ckpt.best_model_path or ckpt.best_model_score is None:
        return {}
    last = trainer.callback_metrics.get(ckpt.monitor)
    if last is not None and float(last) == float(ckpt.best_model_score):
        return {}
    log.info("validating the selected checkpoint %s (%s)", ckpt.best_model_path, ckpt.monitor)
    trainer.validate(
        module, datamodule=datamodule, ckpt_path=ckpt.best_model_path, verbose=False, weights_only=True
    )
    return {k: v for k, v in _scalars(trainer.callback_metrics).items() if k.startswith("val")}


def robustness_table(
    cfg: DictConfig,
    module: TrajectoryModule,
    datamodule: TrajectoryDataModule,
    attacks: list[str],
    output_dir: Path,
) -> dict[str, dict[str, float]]:
    """The tested predictor under `robustness.attacks` on the test split; prints and writes the table."""
    rcfg = cfg.robustness
    built = build_attacks(attacks, datamodule, cfg.data, cfg.paths.cache_dir, key="robustness.attacks")
    built = {
        name: with_steps(a, rcfg.get("steps"), "robustness.steps") if hasattr(a, "steps") else a
        for name, a in built.items()
    }
    results = evaluate_attacks(
        module.predictor,
        datamodule.test_dataloader(),
        built,
        cfg.data.num_samples,
        max_batches=rcfg.get("max_batches"),
        progress=False,
        seed=cfg.seed or 0,
    )
    steps = rcfg.get("steps") or "the attacks' own"
    title = f"{type(module.predictor).__name__} ({module.regime.name} training), test split, {steps} steps"
    (output_dir / "robustness.json").write_text(json.dumps(results, indent=2, sort_keys=True))
    (output_dir / "robustness.md").write_text(report(results, title))
    print(f"\n{title}: clean vs attacked (attacked scenes)\n{format_table(results)}\n")
    return results


def _scalars(values: dict) -> dict[str, float]:
    return {k: float(v) for k, v in values.items() if isinstance(v, torch.Tensor | float | int) and "/" in k}


_MISSING = object()
# a sweep expression of Hydra's override grammar, not a fixed value
SWEEP_VALUE = re.compile(r"^\s*(interval|range|choice|tag|glob)\(|.*,")


class SweepGuard(Callback):
    """Hydra callback of the hparams_search options: before the first trial, refuses a sweep whose search
    space does not fit the configured run (a swept key that does not exist, or another regime / attack
    than the option's), instead of trials that fail one by one or train another regime than the label."""

    def __init__(self, option: str | None, regime: str | None = None, attack: str | None = None) -> None:
        self.option, self.regime, self.attack = option, regime, attack

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        check_sweep(config, self.option, self.regime, self.attack)


def check_sweep(config: DictConfig, option: str | None, regime: str | None, attack: str | None) -> None:
    """Raise ValueError naming hparams_search=<option> when its space or regime does not fit `config`."""
    where = f"hparams_search={option}"
    label = config.get("label") or "this run"
    if regime is not None:
        target = OmegaConf.select(config, "regime._target_")
        want, have = get_class(regime), get_class(target) if target else None
        fits = have is not None and issubclass(have, want) and (want is not Regime or have is Regime)
        if not fits:
            raise ValueError(
                f"{where} sweeps {regime.rsplit('.', 1)[-1]} training, but {label} is configured with regime "
                f"{target}; pick the hparams_search option of that regime (optuna: Rob-ours, optuna_search:"
                " Rob-search, optuna_augment, optuna_benign)"
            )
    if attack is not None:
        target = OmegaConf.select(config, "attack._target_")
        if target is None or not issubclass(get_class(target), get_class(attack)):
            raise ValueError(f"{where} sweeps the training attack {attack}, but attack is {target}")
    params = OmegaConf.select(config, "hydra.sweeper.params") or {}
    missing = [key for key in params if OmegaConf.select(config, key, default=_MISSING) is _MISSING]
    if missing:
        raise ValueError(f"{where} sweeps {missing}, which the configured run ({label}) does not have")
    # key=value on the command line fixes a swept key: the sweeper then runs n_trials copies of one run
    fixed = [
        str(o)
        for o in OmegaConf.select(config, "hydra.overrides.task", default=None) or []
        if str(o).partition("=")[0].lstrip("+~") in params and not SWEEP_VALUE.match(str(o).partition("=")[2])
    ]
    if fixed:
        raise ValueError(
            f"{where} sweeps {sorted(params)}, but the command line fixes {fixed}: every trial would be the "
            "same run; drop the override, give the key a sweep (e.g. interval(0, 1)), or run without "
            "hparams_search"
        )


class SweepSummary(Callback):
    """Hydra callback: sweep_summary.json / .md in the sweep dir, one row per job (overrides, metric)."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep = Path(config.hydra.sweep.dir)
        key = config.get("optimized_metric")
        rows = []
        for job in sorted((p for p in sweep.iterdir() if p.is_dir()), key=lambda p: (len(p.name), p.name)):
            overrides_file, metrics_file = job / ".hydra" / "overrides.yaml", job / "metrics.json"
            if not overrides_file.is_file():
                continue
            metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else {}
            overrides = [str(o) for o in OmegaConf.load(overrides_file)]
            rows.append({"job": job.name, "overrides": overrides, key: metrics.get(key), "metrics": metrics})
        (sweep / "sweep_summary.json").write_text(json.dumps(rows, indent=2))
        lines = [f"| job | {key} | overrides |", "|---|---:|---|"]
        for row in sorted(rows, key=lambda r: (r[key] is None, r[key] or 0.0)):
            value = "-" if row[key] is None else f"{row[key]:.4f}"
            lines.append(f"| {row['job']} | {value} | {' '.join(row['overrides'])} |")
        (sweep / "sweep_summary.md").write_text("\n".join(lines) + "\n")
        log.info("sweep summary: %s", sweep / "sweep_summary.md")


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    with exit_on_checkpoint_error():  # one line naming the file, no traceback
        metrics, _ = train(cfg)
    key = cfg.get("optimized_metric")
    if key and key not in metrics:
        log.warning("optimized_metric=%s is not among the run's metrics %s", key, sorted(metrics))
    return metrics.get(key) if key else None


if __name__ == "__main__":
    main()
