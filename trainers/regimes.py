"""Training regimes of `TrajectoryModule`: how a training batch becomes a loss (`regime=` config group).

- `Benign`: the predictor's own loss.
- `Adversarial` (Rob-ours with `attack=advdo_opt_init`, Rob-search with `attack=search`): the batch is
  attacked first (the attack puts the predictor in eval mode, freezes its parameters, isolates the RNG,
  takes `torch.autograd.grad` w.r.t. the perturbation only and restores everything; by default it
  returns its final iterate, `attack_iterate=last`, which spares the scoring forwards that best-iterate
  selection needs), then the loss is
  taken on the detached adversarial batch, optionally mixed with the clean loss (`clean_weight`).
  Which batches are attacked (`adv_fraction`, a stratified share of each epoch's batches) follows from an
  offset seeded by the epoch, never from the global RNG.
- `Augment`: AdvDO as a model-free data generator (`advdo.augment.DirectionalAugment`); augmented
  histories replace the originals with probability `aug_prob` per eligible agent.

Every regime also carries the attacks that validation and test run (`val_attacks`, with
`val_attack_steps` PGD steps), so benign and robust runs log the same `val_adv/<attack>/...` keys.

Randomness: a step's random numbers come from a seed derived from (regime seed, purpose, epoch,
batch index, rank) (`derive_seed`), so the data order, which comes from the global RNG, does not depend
on what a training step does (attack or not, extra clean loss or not).
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from hydra.utils import get_class, instantiate
from lightning.pytorch.utilities.seed import isolate_rng
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn
from torch.utils.data import DataLoader

from advdo.augment import DirectionalAugment
from advdo.bounds import DatasetBounds
from advdo.fit_cache import FitCache
from advdo.scenes import ITERATES, AttackResult
from advdo.seeding import derive_seed
from data.batch import VEHICLE, SceneBatch
from data.scenes import SceneDataset

log = logging.getLogger(__name__)

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
Attack = Callable[[nn.Module, SceneBatch], AttackResult]
StepKey = tuple[int, int, int]  # (epoch, batch index, global rank)

# checkpoint selection (val/selection_minADE_K): clean val/minADE_K, or val/robust_minADE_K = (clean +
# worst attacked minADE_K over the validation attacks) / 2, both on the attacked batches
SELECTIONS = ("clean", "robust")
# the name under which the clean metrics of the attacked batches are logged (val_adv/clean/minADE_5, ...),
# so no validation attack may take it
ATTACKED_CLEAN = "clean"
# purposes of derived seeds
NOISE, FRACTION, AUGMENT, EVAL, ATTACK, EVAL_CLEAN, CONSISTENCY, ROTATE = 1, 2, 3, 4, 5, 6, 9, 10


def _with_option(attack: Attack, name: str, value, key: str) -> Attack:
    """A shallow copy of `attack` with attribute `name` set; `key` names the config key in errors."""
    if not hasattr(attack, name):
        raise ValueError(f"{key}={value}, but attack {type(attack).__name__} has no {name} option")
    out = copy.copy(attack)
    setattr(out, name, value)
    return out


def with_steps(attack: Attack, steps: int | None, key: str) -> Attack:
    """A copy of `attack` with `steps` PGD steps (None: unchanged); `key` names the config key in errors."""
    if steps is None:
        return attack
    if steps < 0:
        raise ValueError(f"{key} must be >= 0, got {steps}")
    return _with_option(attack, "steps", steps, key)


def with_iterate(attack: Attack, iterate: str | None, key: str) -> Attack:
    """A copy of `attack` returning its `best` or `last` iterate (None: unchanged)."""
    if iterate is None:
        return attack
    if iterate not in ITERATES:
        raise ValueError(f"{key} must be one of {ITERATES} or null, got {iterate!r}")
    return _with_option(attack, "iterate", iterate, key)


class Regime:
    """Benign training; the base of the other regimes (validation attacks, seeds)."""

    name = "benign"

    def __init__(
        self,
        val_attacks: Mapping[str, Attack] | None = None,
        val_attack_steps: int | None = None,
        val_batches: int | None = None,
        seed: int = 0,
        selection: str = "clean",
    ) -> None:
        if ATTACKED_CLEAN in (val_attacks or {}):
            raise ValueError(
                f"regime.val_attacks: the name '{ATTACKED_CLEAN}' is taken by the clean metrics of the "
                f"attacked batches (val_adv/{ATTACKED_CLEAN}/...); give the attack another name"
            )
        self.val_attacks = {  # `none` has no steps
            name: with_steps(a, val_attack_steps, "regime.val_attack_steps") if hasattr(a, "steps") else a
            for name, a in (val_attacks or {}).items()
        }
        if val_batches is not None and val_batches < 0:
            raise ValueError(f"regime.val_batches must be >= 0 or null, got {val_batches}")
        self.val_batches = val_batches
        self.seed = seed
        if selection not in SELECTIONS:
            raise ValueError(f"regime.selection must be one of {SELECTIONS}, got {selection!r}")
        if selection == "robust" and (not self.val_attacks or val_batches == 0):
            raise ValueError(
                "regime.selection=robust needs validation attacks: set regime.val_attacks (and "
                "regime.val_batches > 0), or regime.selection=clean"
            )
        self.selection = selection

    def losses(
        self, predictor: nn.Module, batch: SceneBatch, key: StepKey
    ) -> tuple[dict[str, Tensor], dict[str, float]]:
        """(the predictor's losses, with a 'loss' entry; scalar diagnostics of the regime)."""
        return predictor.loss(batch), {}

    def attacks_val_batch(self, batch_idx: int) -> bool:
        return bool(self.val_attacks) and (self.val_batches is None or batch_idx < self.val_batches)


Benign = Regime


def ramp(start: float, end: float, epoch: int, epochs: int) -> float:
    """Linear schedule: `start` at epoch 0, `end` from epoch `epochs` on (epochs 0: `end` throughout)."""
    if epochs <= 0:
        return end
    return start + (end - start) * min(epoch / epochs, 1.0)


class Adversarial(Regime):
    """Adversarial training (module docstring); `attack_steps` overrides the attack's own steps.

    Beyond the paper (each off by default; docs/robust_training.md):
    - hybrid loss with a schedule: the clean weight ramps linearly from `clean_weight_start` to
      `clean_weight` over `schedule_epochs` epochs;
    - `consistency_weight`: a TRADES-style term, the mean squared distance between the clean and the
      adversarial predicted samples drawn with the same latent draws and dropout masks (K-sample
      trajectories matched sample by sample), over the scored agents;
    - `augmenter` (+ `aug_prob`): directional augmentation of the batch before it is attacked (the clean
      term, if any, uses the augmented batch too);
    - `curriculum = {steps: [s0, s1], eps: [e0, e1], epochs: E}`: attack steps and AdvDO's eps ramp
      linearly from the first to the second value over E epochs;
    - `deterministic_attack`: the attack draws the same latent samples at every step (AdvDO's
      `fixed_latents`), a deterministic path through the CVAE (RobustTraj, Cao et al. 2022).
    """

    name = "adversarial"

    def __init__(
        self,
        attack: Attack,
        attack_steps: int | None = None,
        attack_iterate: str | None = "last",
        clean_weight: float = 0.0,
        adv_fraction: float = 1.0,
        clean_weight_start: float | None = None,
        schedule_epochs: int = 0,
        consistency_weight: float = 0.0,
        augmenter: DirectionalAugment | None = None,
        aug_prob: float = 0.5,
        curriculum: Mapping | None = None,
        deterministic_attack: bool = False,
        **common,
    ) -> None:
        super().__init__(**common)
        for key, value in (("clean_weight", clean_weight), ("clean_weight_start", clean_weight_start)):
            if value is not None and not 0.0 <= value <= 1.0:
                raise ValueError(f"regime.{key} must be in [0, 1], got {value}")
        for key, value in (("adv_fraction", adv_fraction), ("aug_prob", aug_prob)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"regime.{key} must be in [0, 1], got {value}")
        if consistency_weight < 0:
            raise ValueError(f"regime.consistency_weight must be >= 0, got {consistency_weight}")
        if schedule_epochs < 0:
            raise ValueError(f"regime.schedule_epochs must be >= 0, got {schedule_epochs}")
        self.attack = with_iterate(
            with_steps(attack, attack_steps, "regime.attack_steps"), attack_iterate, "regime.attack_iterate"
        )
        if deterministic_attack:
            self.attack = _with_option(self.attack, "fixed_latents", True, "regime.deterministic_attack")
        if hasattr(self.attack, "fit_cache"):  # each record's candidate fits are made once per run
            self.attack = _with_option(self.attack, "fit_cache", FitCache(), "regime.attack")
        self.curriculum = check_curriculum(curriculum, self.attack)
        self.clean_weight, self.adv_fraction = clean_weight, adv_fraction
        self.clean_weight_start, self.schedule_epochs = clean_weight_start, schedule_epochs
        self.consistency_weight = consistency_weight
        self.augmenter, self.aug_prob = augmenter, aug_prob

    def attacks_batch(self, key: StepKey) -> bool:
        """Whether this training batch is attacked: a stratified share `adv_fraction` of each epoch's
        batches. Batch i of epoch e is attacked when floor((i + 1) p + u_e) > floor(i p + u_e), with the
        offset u_e ~ U[0, 1) drawn from (seed, epoch): any n consecutive batches hold floor(n p) or
        ceil(n p) attacked ones (a Bernoulli draw per batch would scatter that count by sqrt(n p (1 - p))),
        the same on every rank and independent of the global RNG."""
        p = self.adv_fraction
        if p >= 1.0:
            return True
        g = torch.Generator().manual_seed(derive_seed(self.seed, FRACTION, key[0]))
        u = float(torch.rand((), generator=g, dtype=torch.float64))
        i = key[1]
        return math.floor((i + 1) * p + u) > math.floor(i * p + u)

    def clean_weight_at(self, epoch: int) -> float:
        start = self.clean_weight if self.clean_weight_start is None else self.clean_weight_start
        return ramp(start, self.clean_weight, epoch, self.schedule_epochs)

    def step_attack(self, key: StepKey) -> Attack:
        """The training attack of one step, seeded from (regime seed, epoch, batch, rank): every batch sees
        fresh model noise (latent samples, random agent choice), reproducibly; with a curriculum, its
        steps and eps at this epoch."""
        attack = self.attack
        if hasattr(attack, "seed"):
            attack = _with_option(attack, "seed", derive_seed(self.seed, ATTACK, *key), "attack.seed")
        if self.curriculum is not None:
            c, epoch = self.curriculum, key[0]
            attack = copy.copy(attack)
            attack.steps = round(ramp(*c["steps"], epoch, c["epochs"]))
            if c.get("eps") is not None:
                attack.eps = ramp(*c["eps"], epoch, c["epochs"])
        return attack

    def losses(
        self, predictor: nn.Module, batch: SceneBatch, key: StepKey
    ) -> tuple[dict[str, Tensor], dict[str, float]]:
        info: dict[str, float] = {}
        if self.augmenter is not None:
            batch, info = augment(self.augmenter, batch, self.aug_prob, self.seed, key)
        if not self.attacks_batch(key):
            return predictor.loss(batch), {**info, "attacked_batch": 0.0}
        attack = self.step_attack(key)
        result = attack(predictor, batch)
        adv_batch = result.batch.replace(
            hist=result.batch.hist.detach(), heading=result.batch.heading.detach()
        )
        adv = predictor.loss(adv_batch)
        info.update({"attacked_batch": 1.0, **attack_summary(result)})
        if self.curriculum is not None:
            info["attack_steps"] = float(attack.steps)
            if hasattr(attack, "eps"):
                info["attack_eps"] = float(attack.eps)
        w = self.clean_weight_at(key[0])
        losses = adv
        if w > 0.0:
            clean = predictor.loss(batch)
            losses = {name: (1 - w) * adv[name] + w * clean[name] for name in adv.keys() & clean.keys()}
            losses["loss_adv"], losses["loss_clean"] = adv["loss"].detach(), clean["loss"].detach()
            info["clean_weight"] = w
        if self.consistency_weight > 0.0:
            term = consistency(predictor, batch, adv_batch, derive_seed(self.seed, CONSISTENCY, *key))
            losses = {**losses, "loss": losses["loss"] + self.consistency_weight * term}
            losses["consistency"] = term.detach()
        return losses, info


def check_curriculum(curriculum: Mapping | None, attack: Attack) -> dict | None:
    """regime.curriculum as {steps: (s0, s1), eps: (e0, e1) | None, epochs: E}, validated."""
    if curriculum is None:
        return None
    unknown = set(curriculum) - {"steps", "eps", "epochs"}
    if unknown:
        raise ValueError(f"regime.curriculum has unknown keys {sorted(unknown)} (steps, eps, epochs)")
    out = {"epochs": int(curriculum.get("epochs", 0)), "eps": None}
    steps = curriculum.get("steps") or [attack.steps, attack.steps]
    if len(steps) != 2 or min(steps) < 0:
        raise ValueError(f"regime.curriculum.steps must be [start, end] >= 0, got {steps}")
    out["steps"] = (int(steps[0]), int(steps[1]))
    if curriculum.get("eps") is not None:
        eps = curriculum["eps"]
        if not hasattr(attack, "eps"):
            raise ValueError(
                f"regime.curriculum.eps needs an attack with eps (AdvDO), not {type(attack).__name__}"
            )
        if len(eps) != 2 or min(eps) <= 0:
            raise ValueError(f"regime.curriculum.eps must be [start, end] > 0, got {eps}")
        out["eps"] = (float(eps[0]), float(eps[1]))
    if out["epochs"] < 0:
        raise ValueError(f"regime.curriculum.epochs must be >= 0, got {out['epochs']}")
    return out


def consistency(predictor: nn.Module, clean: SceneBatch, adv: SceneBatch, seed: int) -> Tensor:
    """Mean squared distance between clean and adversarial predicted samples under the same random draws
    (latents, dropout), over the scored agents, samples and future steps (m^2)."""
    with isolate_rng():
        torch.manual_seed(seed)
        clean_samples = predictor(clean).samples
    with isolate_rng():
        torch.manual_seed(seed)
        adv_samples = predictor(adv).samples
    sq = ((adv_samples - clean_samples) ** 2).sum(-1).mean((-1, -2))  # [B, N]
    mask = clean.pred_mask.to(sq.dtype)
    return (sq * mask).sum() / mask.sum().clamp(min=1)


class Augment(Regime):
    """Directional deviation augmentation (module docstring)."""

    name = "augment"

    def __init__(self, augmenter: DirectionalAugment, aug_prob: float = 0.5, **common) -> None:
        super().__init__(**common)
        if not 0.0 <= aug_prob <= 1.0:
            raise ValueError(f"regime.aug_prob must be in [0, 1], got {aug_prob}")
        self.augmenter, self.aug_prob = augmenter, aug_prob

    def losses(
        self, predictor: nn.Module, batch: SceneBatch, key: StepKey
    ) -> tuple[dict[str, Tensor], dict[str, float]]:
        augmented, info = augment(self.augmenter, batch, self.aug_prob, self.seed, key)
        return predictor.loss(augmented), info


def augment(
    augmenter: DirectionalAugment, batch: SceneBatch, prob: float, seed: int, key: StepKey
) -> tuple[SceneBatch, dict[str, float]]:
    """The step's augmented batch (draws seeded by the step key) and its diagnostics: the share of
    eligible agents augmented and their mean displacement (m)."""
    g = torch.Generator().manual_seed(derive_seed(seed, AUGMENT, *key))
    out = augmenter(batch, prob, g)
    count = int(out.augmented.sum())
    info = {
        "augmented": count / max(int(augmenter.eligible(batch).sum()), 1),
        "aug_deviation": float(out.deviation.sum()) / max(count, 1),
    }
    return out.batch, info


def attack_summary(result: AttackResult) -> dict[str, float]:
    """Scalar diagnostics of a training attack: share of scenes attacked, objective gain, deviation."""
    attacked = result.attacked
    n = max(int(attacked.sum()), 1)
    out = {"attacked_scenes": float(attacked.float().mean()) if attacked.numel() else 0.0}
    d = result.diagnostics
    # best iterate: gain over the input; last iterate: gain from the first to the last scored iterate
    for end, start in (("objective", "objective_benign"), ("objective_last_scored", "objective_first")):
        if end in d and start in d:
            out["objective_gain"] = float(((d[end] - d[start]) * attacked).sum()) / n
    if "deviation_mean" in d:
        out["deviation"] = float((d["deviation_mean"] * attacked).sum()) / n
    return out


# ---- building regimes and attacks from configs (train.py, benchmarks, eval) ----


def attack_config(name: str, data_cfg: DictConfig, key: str = "regime.val_attacks") -> DictConfig:
    """conf/attack/<name>.yaml with its `${data.*}` interpolations resolved against `data_cfg`; `key`
    names the config key that listed it, in errors."""
    path = CONF_DIR / "attack" / f"{name}.yaml"
    if not path.is_file():
        options = sorted(p.stem for p in (CONF_DIR / "attack").glob("*.yaml"))
        raise ValueError(f"unknown attack {name!r} ({key}); options: {options}")
    root = OmegaConf.create({"data": OmegaConf.to_container(data_cfg, resolve=True)})
    root.attack = OmegaConf.load(path)
    return root.attack


def needs_stats(node: DictConfig) -> bool:
    """Is this a `search` attack config whose dataset-statistics bounds are not given yet."""
    return (
        str(node.get("_target_", "")).endswith(".Search")
        and node.get("bounds", "stats") == "stats"
        and OmegaConf.is_missing(node, "stats")
    )


def stats_path(data_cfg: DictConfig, cache_dir: str | Path) -> Path:
    """Where the training split's DatasetBounds are cached, keyed by the data source config and its train
    files (path, size, mtime); train.py and eval.py share it."""
    files = instantiate(data_cfg.source).files("train")
    keyed = {
        "source": OmegaConf.to_container(data_cfg.source, resolve=True),
        "files": [(str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files],
        "max_train_records": data_cfg.get("max_train_records"),
    }
    key = hashlib.sha1(json.dumps(keyed, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return Path(cache_dir).expanduser() / f"bounds-{data_cfg.name}-{key}.json"


def dataset_bounds(datamodule, data_cfg: DictConfig, cache_dir: str | Path) -> Path:
    """The train split's DatasetBounds JSON (computed once, in order, without touching the global RNG)."""
    path = stats_path(data_cfg, cache_dir)
    if path.is_file():
        return path
    ds = datamodule.dataset("train")
    log.info("computing dataset-statistics bounds of %s for the search attack -> %s", ds.name, path)
    no_maps = SceneDataset(ds.arrays, ds.dt, None, ds.dense_dt, ds.dense_hist_steps, ds.name)
    with isolate_rng():
        loader = DataLoader(no_maps, batch_size=256, shuffle=False, collate_fn=no_maps.collate)
        bounds = DatasetBounds.from_batches(loader, source=ds.name)
    bounds.save(path)  # atomic: DDP ranks and parallel jobs may compute it at the same time
    return path


def build_attack(node: DictConfig, datamodule, data_cfg: DictConfig, cache_dir: str | Path) -> Attack:
    """Instantiate an attack config; a `search` attack gets the training split's statistics bounds."""
    node = copy.deepcopy(node)
    if needs_stats(node):
        node.stats = str(dataset_bounds(datamodule, data_cfg, cache_dir))
    return instantiate(node, _convert_="all")


def build_attacks(
    names: list[str], datamodule, data_cfg: DictConfig, cache_dir: str | Path, key: str = "regime.val_attacks"
) -> dict[str, Attack]:
    """{name: attack} for conf/attack names (the paper's settings; override steps with `with_steps`)."""
    return {
        name: build_attack(attack_config(name, data_cfg, key), datamodule, data_cfg, cache_dir)
        for name in names
    }


def check_augmentable(datamodule, data_cfg: DictConfig) -> None:
    """regime=augment moves vehicles only (`DirectionalAugment.eligible`): refuse a training split without
    any, where the run would silently be benign training (ETH/UCY has pedestrians only)."""
    arrays = datamodule.dataset("train").arrays
    if not ((arrays.agent_type == VEHICLE) & arrays.agent_mask).any():
        raise ValueError(
            f"regime=augment augments vehicles only, but the train split of data={data_cfg.get('name')} has "
            "none (the run would be benign training): use regime=benign, or a dataset with vehicles"
        )


def build_regime(cfg: DictConfig, datamodule) -> Regime:
    """The configured regime (cfg.regime) with its training attack (cfg.attack) and validation attacks."""
    rcfg = cfg.regime
    cache_dir = cfg.paths.cache_dir
    if issubclass(get_class(rcfg._target_), Augment) and datamodule is not None:
        check_augmentable(datamodule, cfg.data)
    val_names = list(rcfg.get("val_attacks") or [])
    kwargs = {
        "val_attacks": build_attacks(val_names, datamodule, cfg.data, cache_dir),
        "seed": cfg.seed or 0,
    }
    if issubclass(get_class(rcfg._target_), Adversarial):
        if cfg.get("attack") is None:
            raise ValueError("regime=adversarial needs an attack: set attack=advdo_opt_init|search")
        kwargs["attack"] = build_attack(cfg.attack, datamodule, cfg.data, cache_dir)
    rest = OmegaConf.masked_copy(rcfg, [k for k in rcfg if k != "val_attacks"])
    return instantiate(rest, _partial_=True)(**kwargs)
