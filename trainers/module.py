"""TrajectoryModule (contract): trains and evaluates any Predictor with Lightning.

Training takes the loss of the configured regime (`trainers.regimes`: benign `predictor.loss(batch)`,
adversarial training, directional augmentation); its random numbers come from a seed derived from
(regime seed, epoch, batch index, rank) under `isolate_rng`, so the data order never depends on what a
training step does. Validation and test draw K samples and update `TrajectoryMetrics` (logged as
`val/minADE_5`, `test/minFDE_5`, ...), and the same again on the batch attacked by each of the regime's
validation attacks (`val_adv/<attack>/minADE_5`, `test_adv/<attack>/...`, with the clean metrics of those
batches as `val_adv/clean/...` and the attack's diagnostics: share of scenes attacked, objective
before/after, deviation, and the share of adversarial histories whose data-rate controls leave the
physical bounds next to that share for the clean histories).
Figures of a few validation scenes, clean and attacked, go to TensorBoard every validation epoch. The
model's constructor config is stored in the checkpoint's hyperparameters so `load_predictor` can rebuild
it without the original run directory.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.seed import isolate_rng
from torch import Tensor, nn
from torchmetrics import MeanMetric

from advdo.bounds import PhysicalBounds, physical_violated
from advdo.scenes import AttackResult
from data.batch import SceneBatch
from models.base import Predictor
from models.checkpoint import (
    CheckpointError,
    instantiate_predictor,
    load_checkpoint,
    load_weights,
    predictor_state,
    stored_model_config,
)
from trainers.metrics import TrajectoryMetrics
from trainers.plotting import plot_scenes
from trainers.regimes import ATTACKED_CLEAN, EVAL, EVAL_CLEAN, NOISE, ROTATE, Benign, Regime, derive_seed

STAGES = ("val", "test")
# per-scene attack diagnostics averaged over the attacked scenes ("attacked": over all scenes)
DIAGNOSTICS = (
    "attacked",
    "objective",
    "objective_benign",
    "deviation_mean",
    "deviation_max",
    "violation_rate",
    "violation_rate_clean",
)


class TrajectoryModule(L.LightningModule):
    def __init__(
        self,
        predictor: Predictor,
        num_samples: int,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        scheduler_interval: str = "epoch",
        lr: float = 1e-3,
        model_config: dict | None = None,
        figure_scenes: int = 4,
        regime: Regime | None = None,
        train_rotation_deg: float | None = None,
    ) -> None:
        super().__init__()
        if train_rotation_deg is not None and not 0 < train_rotation_deg <= 360:
            raise ValueError(f"data.train_rotation_deg must be in (0, 360] or null, got {train_rotation_deg}")
        self.train_rotation_deg = train_rotation_deg
        self.save_hyperparameters(ignore=["predictor", "optimizer", "scheduler", "regime"])
        self.predictor = predictor
        self.num_samples = num_samples
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.regime = regime or Benign()
        self.hparams["regime_name"] = self.regime.name
        self.val_metrics = TrajectoryMetrics(num_samples)
        self.test_metrics = TrajectoryMetrics(num_samples)
        attacks = list(self.regime.val_attacks)
        # torchmetrics states are not persistent: checkpoints keep only `predictor.*` weights
        self.adv_metrics = nn.ModuleDict(
            {s: nn.ModuleDict({a: TrajectoryMetrics(num_samples) for a in attacks}) for s in STAGES}
        )
        # the clean metrics again on the attacked batches only (val_adv/clean/...): the robust criterion's
        # clean term, on the same records as its attacked term
        self.attacked_clean_metrics = nn.ModuleDict({s: TrajectoryMetrics(num_samples) for s in STAGES})
        self.adv_diagnostics = nn.ModuleDict(
            {
                s: nn.ModuleDict({a: nn.ModuleDict({d: MeanMetric() for d in DIAGNOSTICS}) for a in attacks})
                for s in STAGES
            }
        )
        self._figure_batch: tuple[SceneBatch, Tensor] | None = None
        self._adv_figures: dict[str, tuple[SceneBatch, Tensor, AttackResult, Tensor]] = {}

    def forward(self, batch: SceneBatch, num_samples: int | None = None):
        return self.predictor(batch, num_samples=num_samples or self.num_samples)

    def training_step(self, batch: SceneBatch, batch_idx: int) -> Tensor:
        key = (self.current_epoch, batch_idx, self.global_rank)
        if self.train_rotation_deg is not None:
            batch = self.rotation_augment(batch, key)
        with isolate_rng():
            torch.manual_seed(derive_seed(self.regime.seed, NOISE, *key))
            losses, info = self.regime.losses(self.predictor, batch, key)
        for name, value in losses.items():
            self.log(f"train/{name}", value, prog_bar=name == "loss", batch_size=batch.batch_size)
        for name, value in info.items():
            self.log(f"train_{self.regime.name}/{name}", value, batch_size=batch.batch_size)
        return losses["loss"]

    def rotation_augment(self, batch: SceneBatch, key: tuple[int, int, int]) -> SceneBatch:
        """Each training scene turned about its frame's origin by a multiple of `train_rotation_deg`,
        drawn per scene from a seed derived from the step (Trajectron++'s `augment`: multiples of 15°)."""
        g = torch.Generator().manual_seed(derive_seed(self.regime.seed, ROTATE, *key))
        choices = max(int(360 // self.train_rotation_deg), 1)
        steps = torch.randint(0, choices, (batch.batch_size,), generator=g)
        return batch.rotated(torch.deg2rad(steps * self.train_rotation_deg).to(batch.device))

    def _evaluate(self, batch: SceneBatch, batch_idx: int, metrics: TrajectoryMetrics) -> Tensor:
        """Clean predictions, their latent draws seeded by the batch: validating a checkpoint again (or
        after other training steps) gives the same metrics."""
        with isolate_rng(), torch.no_grad():
            torch.manual_seed(derive_seed(self.regime.seed, EVAL_CLEAN, batch_idx, self.global_rank))
            samples = self(batch).samples
        metrics.update(samples, batch)
        return samples

    def _evaluate_attacks(self, stage: str, batch: SceneBatch, batch_idx: int, samples: Tensor) -> None:
        """Attack the batch with every validation attack and score the predictions on the result."""
        if not self.regime.attacks_val_batch(batch_idx):
            return
        self.attacked_clean_metrics[stage].update(samples, batch)
        for name, attack in self.regime.val_attacks.items():
            with isolate_rng():
                result = attack(self.predictor, batch)
                torch.manual_seed(derive_seed(self.regime.seed, EVAL, batch_idx, self.global_rank))
                with torch.no_grad():
                    adv_samples = self(result.batch).samples
            self.adv_metrics[stage][name].update(adv_samples, result.batch)
            self._update_diagnostics(self.adv_diagnostics[stage][name], batch, result)
            if stage == "val" and batch_idx == 0:
                self._adv_figures[name] = (batch, samples, result, adv_samples)

    @staticmethod
    def _update_diagnostics(meters: nn.ModuleDict, batch: SceneBatch, result: AttackResult) -> None:
        attacked = result.attacked.to(batch.hist.dtype)
        meters["attacked"].update(attacked)
        for key in ("objective", "objective_benign", "deviation_mean", "deviation_max"):
            if key in result.diagnostics:
                meters[key].update(result.diagnostics[key].to(attacked.dtype), attacked)
        adv, clean = adversary_violations(batch, result)
        meters["violation_rate"].update(adv.to(attacked.dtype), attacked)
        meters["violation_rate_clean"].update(clean.to(attacked.dtype), attacked)

    def _log_attacks(self, stage: str) -> tuple[dict[str, Tensor], dict[str, Tensor] | None]:
        """Log and return the attacked metrics {attack: {metric: value}} of this epoch and the clean
        metrics on the same batches (None when no batch was attacked)."""
        attacked, clean = {}, None
        clean_metrics = self.attacked_clean_metrics[stage]
        if clean_metrics.update_called:
            clean = clean_metrics.compute()
            self.log_dict({f"{stage}_adv/{ATTACKED_CLEAN}/{k}": v for k, v in clean.items()})
        clean_metrics.reset()
        for name in self.regime.val_attacks:
            metrics = self.adv_metrics[stage][name]
            if metrics.update_called:
                attacked[name] = metrics.compute()
                self.log_dict({f"{stage}_adv/{name}/{k}": v for k, v in attacked[name].items()})
            metrics.reset()
            for key, meter in self.adv_diagnostics[stage][name].items():
                if meter.update_called:
                    self.log(f"{stage}_adv/{name}/{key}", meter.compute())
                meter.reset()
        return attacked, clean

    def validation_step(self, batch: SceneBatch, batch_idx: int) -> None:
        samples = self._evaluate(batch, batch_idx, self.val_metrics)
        if batch_idx == 0:
            self._figure_batch = (batch, samples)
        self._evaluate_attacks("val", batch, batch_idx, samples)

    def on_validation_epoch_end(self) -> None:
        values = self.val_metrics.compute()
        self.log_dict({f"val/{k}": v for k, v in values.items()}, prog_bar=True, sync_dist=False)
        self.val_metrics.reset()
        attacked, clean = self._log_attacks("val")
        ade = f"minADE_{self.num_samples}"
        selection = values[ade]
        if attacked:  # the robust criterion: (clean + worst attacked) / 2, both on the attacked batches
            robust = (clean[ade] + torch.stack([m[ade] for m in attacked.values()]).amax()) / 2
            self.log(f"val/robust_{ade}", robust)
            selection = robust if self.regime.selection == "robust" else selection
        self.log(f"val/selection_{ade}", selection)
        self._log_figure("val/scenes")
        self._log_adv_figures()

    def test_step(self, batch: SceneBatch, batch_idx: int) -> None:
        samples = self._evaluate(batch, batch_idx, self.test_metrics)
        self._evaluate_attacks("test", batch, batch_idx, samples)

    def on_test_epoch_end(self) -> None:
        values = self.test_metrics.compute()
        self.log_dict({f"test/{k}": v for k, v in values.items()})
        self.test_metrics.reset()
        self._log_attacks("test")

    def _log_figure(self, tag: str) -> None:
        if self._figure_batch is None or self.trainer.sanity_checking:
            return
        loggers = [lg for lg in self.loggers if isinstance(lg, TensorBoardLogger)]
        if loggers and self.trainer.is_global_zero:
            batch, samples = self._figure_batch
            fig = plot_scenes(batch, samples, self.hparams.figure_scenes, title=f"epoch {self.current_epoch}")
            for lg in loggers:
                lg.experiment.add_figure(tag, fig, global_step=self.global_step)
        self._figure_batch = None

    def _log_adv_figures(self) -> None:
        """Attacked scenes: original (dashed) and adversarial (purple) history, clean and attacked samples."""
        figures, self._adv_figures = self._adv_figures, {}
        loggers = [lg for lg in self.loggers if isinstance(lg, TensorBoardLogger)]
        if not loggers or self.trainer.sanity_checking or not self.trainer.is_global_zero:
            return
        for name, (batch, samples, result, adv_samples) in figures.items():
            rows = result.attacked.nonzero().flatten()[: self.hparams.figure_scenes]
            if rows.numel() == 0:
                continue
            scenes = result.scene_index[rows]
            fig = plot_scenes(
                batch.index(scenes),
                samples[scenes],
                len(rows),
                adv_samples=adv_samples[rows],
                adv_batch=result.batch.index(rows),
                adv_index=result.adv_index[rows],
                title=f"{name}, epoch {self.current_epoch}",
            )
            for lg in loggers:
                lg.experiment.add_figure(f"val_adv/{name}/scenes", fig, global_step=self.global_step)

    def configure_optimizers(self):
        if not self.predictor.trainable:
            raise ValueError(
                f"model {type(self.predictor).__name__} has no trainable parameters; use train=false"
            )
        lr = self.hparams.lr
        groups = (
            self.predictor.param_groups(lr)
            if hasattr(self.predictor, "param_groups")
            else [{"params": [p for p in self.predictor.parameters() if p.requires_grad]}]
        )
        factory = self.optimizer_factory or torch.optim.Adam
        optimizer = factory(groups, lr=lr)
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer)
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": self.hparams.scheduler_interval},
        }


def adversary_violations(batch: SceneBatch, result: AttackResult) -> tuple[Tensor, Tensor]:
    """Per result row [B']: do the adversarial agent's history's data-rate controls leave the physical
    bounds (attacked history, clean history)."""
    rows = torch.arange(result.batch.batch_size, device=batch.device)
    adv = result.adv_index.clamp(min=0)
    clean = batch.hist[result.scene_index, adv]
    mask = batch.hist_mask[result.scene_index, adv]
    bounds = PhysicalBounds()
    return (
        physical_violated(result.batch.hist[rows, adv], mask, batch.dt, bounds),
        physical_violated(clean, mask, batch.dt, bounds),
    )


def check_checkpoint_data(
    model_config: dict, data_cfg, ckpt_path: str | Path, key: str = "ckpt_path"
) -> None:
    """A checkpoint's model must have been trained with the configured history / future lengths
    (CheckpointError naming the file and `key`)."""
    for name in ("hist_len", "fut_len"):
        if name in model_config and model_config[name] != data_cfg[name]:
            raise CheckpointError(
                ckpt_path,
                key,
                f"was trained with {name}={model_config[name]}, but data.{name}={data_cfg[name]}",
                f"a checkpoint of the configured data (or data.{name}={model_config[name]})",
            )


def load_predictor(
    ckpt_path: str | Path, map_location: str = "cpu", key: str = "ckpt_path"
) -> tuple[Predictor, dict]:
    """Rebuild the predictor stored in a TrajectoryModule checkpoint (its config is in the hparams), loaded
    safely by `models.checkpoint`; CheckpointError naming the file and `key` when it cannot be."""
    ckpt = load_checkpoint(ckpt_path, key=key, map_location=map_location)
    model_config = stored_model_config(ckpt, ckpt_path, key, hint="pass model=... to rebuild the model")
    state = predictor_state(ckpt, ckpt_path, key)
    predictor = instantiate_predictor(model_config)
    load_weights(predictor, state, ckpt_path, key, what=f"its own model config ({model_config['_target_']})")
    return predictor, ckpt.get("hyper_parameters", {})


class SafeCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint reads (resume with `fit(ckpt_path=...)`, `test` / `validate` of the best
    checkpoint) through `models.checkpoint.load_checkpoint`: weights_only=True whatever Lightning asks."""

    def load_checkpoint(self, path, map_location="cpu", weights_only=None) -> dict[str, Any]:
        return load_checkpoint(path, key="ckpt_path", map_location=map_location)
