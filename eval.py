"""Robustness of a predictor under attacks: `python eval.py [ckpt_path=...] [attacks=[...]] [key=value ...]`.

A thin Hydra wrapper around `evaluate(cfg)`: loads only the scored split, rebuilds the predictor from the
checkpoint (or `model=...` without one), wraps it in `defence` if one is configured (`models.defence`),
runs every attack of `attacks` (`trainers.robustness`) and writes `robustness.json`, `robustness.md`,
`attacks.yaml` (the resolved attack configs), `figures/` and `tensorboard/` in the run dir. `search` needs
dataset-statistics bounds of the TRAINING split: they are computed once (the train split is loaded for that
only) and cached as JSON under `paths.cache_dir`.
"""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf, open_dict
from torch import nn
from torch.utils.data import DataLoader

from advdo.bounds import PhysicalBounds
from data.datamodule import datamodule_from_config
from models.checkpoint import exit_on_checkpoint_error, instantiate_predictor, load_checkpoint
from models.defence import check_attacks, defended, describe
from trainers import regimes
from trainers.module import check_checkpoint_data, load_predictor
from trainers.robustness import evaluate_attacks, report

log = logging.getLogger(__name__)
CONF = Path(__file__).resolve().parent / "conf"
SHORT_NAMES = {
    "none": "none",
    "search": "search",
    "search_star": "search_star",
    "opt_end": "advdo_opt_end",
    "opt_init": "advdo_opt_init",
    "sequential": "advdo_sequential",
    "adaptive": "adaptive",
}
SPLITS = ("test", "val")


def attack_file(name: str) -> str:
    """conf/attack file stem of an `attacks` entry (a short name or a file name)."""
    files = sorted(p.stem for p in (CONF / "attack").glob("*.yaml"))
    if name in SHORT_NAMES:
        return SHORT_NAMES[name]
    if name in files:
        return name
    raise ValueError(
        f"attacks: unknown attack {name!r}; choose from {sorted(SHORT_NAMES)} "
        f"or a file of conf/attack/: {files}"
    )


def attack_configs(cfg: DictConfig) -> dict[str, DictConfig]:
    """Row name -> attack config (interpolations resolved against cfg.data, overrides applied)."""
    if cfg.get("attack") is not None:
        nodes = {_attack_choice(): OmegaConf.to_container(cfg.attack)}
    else:
        names = list(cfg.attacks or [])
        if not names:
            raise ValueError("attacks: empty; list at least one, e.g. attacks=[none,opt_init]")
        if len(set(names)) != len(names):
            raise ValueError(f"attacks: duplicate names in {names}")
        nodes = {
            name: OmegaConf.to_container(OmegaConf.load(CONF / "attack" / f"{attack_file(name)}.yaml"))
            for name in names
        }
    overrides = cfg.get("attack_overrides") or {}
    unknown = sorted(set(overrides) - set(nodes))
    if unknown:
        raise ValueError(f"attack_overrides: {unknown} are not among the evaluated attacks {list(nodes)}")
    data = OmegaConf.to_container(cfg.data, resolve=True)
    out = {}
    for name, node in nodes.items():
        root = OmegaConf.create({"data": data, "attack": node})
        if name in overrides:
            root = OmegaConf.merge(root, {"attack": overrides[name]})
        out[name] = root.attack
    return out


def _attack_choice() -> str:
    """The conf/attack file chosen with `attack=...` (names the row)."""
    try:
        return HydraConfig.get().runtime.choices["attack"]
    except ValueError:  # composed without Hydra's runtime (tests)
        return "attack"


def build_predictor(cfg: DictConfig, key: str = "ckpt_path") -> nn.Module:
    """The checkpoint's predictor (its stored model config), or `model` untrained without ckpt_path, inside
    `defence` when one is configured; `key` names where the checkpoint came from in a CheckpointError
    (`--ckpts` for benchmarks.transfer)."""
    if cfg.get("ckpt_path"):
        predictor, hparams = load_predictor(cfg.ckpt_path, map_location=cfg.device, key=key)
        model_config = hparams.get("model_config", {})
        check_checkpoint_data(model_config, cfg.data, cfg.ckpt_path, key)
        log.info(
            "predictor %s from %s (the model group is ignored)", model_config.get("_target_"), cfg.ckpt_path
        )
    else:
        predictor = instantiate_predictor(cfg.model)
        if predictor.trainable:
            log.warning("no ckpt_path: evaluating an untrained %s", type(predictor).__name__)
    return defended(predictor, cfg.get("defence")).to(cfg.device)


def dataset_bounds(cfg: DictConfig) -> Path:
    """JSON of the training split's DatasetBounds, computed once into paths.cache_dir (or the run dir);
    the same cache entry as training's (`trainers.regimes.dataset_bounds`)."""
    datamodule = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=cfg.get("seed") or 0)
    return regimes.dataset_bounds(datamodule, cfg.data, cfg.paths.cache_dir or cfg.paths.output_dir)


def scored_loader(cfg: DictConfig, extra_history: int = 0) -> DataLoader:
    """Loader of the scored split only; `extra_history` more history steps for consecutive frames."""
    split = cfg.eval.split
    if split not in SPLITS:
        raise ValueError(f"eval.split must be one of {SPLITS}, got {split!r}")
    if extra_history:
        cfg = copy.deepcopy(cfg)
        with open_dict(cfg):
            cfg.data.hist_len = cfg.data.hist_len + extra_history
    datamodule = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=cfg.get("seed") or 0)
    return datamodule.test_dataloader() if split == "test" else datamodule.val_dataloader()


def tensorboard_logger(cfg: DictConfig) -> TensorBoardLogger | None:
    """The TensorBoard logger of `cfg.logger`, if one is configured (figures go there)."""
    for conf in (cfg.get("logger") or {}).values():
        if conf is not None:
            logger = instantiate(conf)
            if isinstance(logger, TensorBoardLogger):
                return logger
    return None


def evaluate(cfg: DictConfig) -> dict[str, dict[str, Any]]:
    """Run every configured attack; writes the outputs in paths.output_dir and returns robustness.json."""
    if cfg.get("seed") is not None:
        L.seed_everything(cfg.seed)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    if cfg.get("ckpt_path"):  # a bad file fails now, not after the dataset bounds (loaded again below)
        load_checkpoint(cfg.ckpt_path, key="ckpt_path")
    configs = attack_configs(cfg)
    if any(c.get("bounds") == "stats" and OmegaConf.is_missing(c, "stats") for c in configs.values()):
        stats = str(dataset_bounds(cfg))
        for c in configs.values():
            if c.get("bounds") == "stats" and OmegaConf.is_missing(c, "stats"):
                c.stats = stats
    resolved = {name: OmegaConf.to_container(c, resolve=True) for name, c in configs.items()}
    (output_dir / "attacks.yaml").write_text(OmegaConf.to_yaml(resolved))
    attacks = {name: instantiate(c) for name, c in configs.items()}
    predictor = build_predictor(cfg)
    check_attacks(predictor, attacks)
    tb = tensorboard_logger(cfg)
    groups: dict[int, dict] = {}
    for name, attack in attacks.items():
        groups.setdefault(getattr(attack, "num_frames", 1), {})[name] = attack
    results: dict[str, dict[str, Any]] = {}
    records: dict[str, dict[str, list]] | None = {} if cfg.eval.get("records") else None
    for frames, group in sorted(groups.items()):
        results |= evaluate_attacks(
            predictor,
            scored_loader(cfg, frames - 1),
            group,
            cfg.data.num_samples,
            max_batches=cfg.eval.max_batches,
            figures=cfg.eval.figures,
            figure_dir=output_dir / "figures",
            tb_logger=tb,
            progress=cfg.eval.progress,
            progress_interval_s=cfg.eval.progress_interval_s,
            seed=cfg.get("seed") or 0,
            figure_scenes=cfg.eval.figure_scenes,
            bounds=PhysicalBounds(**cfg.eval.bounds),
            realism=cfg.eval.realism,
            records=records,
            score_draws=cfg.eval.score_draws,
        )
    results = {name: results[name] for name in attacks}
    (output_dir / "robustness.json").write_text(json.dumps(results, indent=2))
    if records is not None:  # per attacked scene row, for scene-bootstrap intervals (trainers.bootstrap)
        (output_dir / "records.json").write_text(json.dumps(records))
    model = cfg.ckpt_path or f"{cfg.model._target_} (no checkpoint)"
    defence = describe(predictor)
    notes = [
        f"model: {model}",
        f"data: {cfg.data.name}, split {cfg.eval.split}"
        + (f", first {cfg.eval.max_batches} batches" if cfg.eval.max_batches else ", all batches"),
        *([f"defence: {defence}"] if defence else []),
        f"K = {cfg.data.num_samples}"
        + (
            f", prediction metrics averaged over {cfg.eval.score_draws} latent draws"
            if cfg.eval.score_draws > 1
            else ""
        )
        + "; rates (MR, ORR, VR, changes) in percent, distances in metres",
        "metrics over the scored agents of the attacked scenes unless the table says otherwise",
    ]
    if len(groups) > 1:
        notes.append("consecutive-frame rows are scored on their L_p windows of longer-history scenes")
    (output_dir / "robustness.md").write_text(report(results, "Robustness", notes))
    if tb is not None:
        tb.experiment.flush()
    log.info("outputs: %s", output_dir.resolve())
    print(
        f"Robustness outputs: {output_dir.resolve()} (robustness.json, robustness.md, "
        + ("records.json, " if records is not None else "")
        + "figures/, tensorboard/)"
    )
    return results


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    with exit_on_checkpoint_error():  # one line naming the file, no traceback
        evaluate(cfg)


if __name__ == "__main__":
    main()
