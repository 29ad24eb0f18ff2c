"""Training progress as log lines, for runs whose output is not a terminal.

The Rich progress bar draws only on a terminal: under `nohup`, a cluster scheduler or
`benchmarks.robust_grid` (output to `job.log`) it prints nothing until the epoch ends, so a 50-minute
robust epoch looks hung. `LogProgress` logs where the epoch is, at most every `interval_s` seconds:

    epoch 1/1: batch 120/319 (38 %), 7.5 min, ~12.4 min left in the epoch, train/loss 6.912
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

import lightning as L

log = logging.getLogger(__name__)


class LogProgress(L.Callback):
    """Log the epoch's batch count, elapsed time, an ETA and the last train/loss every `interval_s`
    seconds and at each epoch's end. It stays quiet when stderr is a terminal, where the progress bar
    already shows this."""

    def __init__(self, interval_s: float = 300.0) -> None:
        if interval_s < 0:
            raise ValueError(f"callbacks.log_progress.interval_s must be >= 0, got {interval_s}")
        self.interval_s = interval_s
        self._epoch_start = self._last_log = 0.0

    @property
    def active(self) -> bool:
        return not sys.stderr.isatty()

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._epoch_start = self._last_log = time.monotonic()

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        now = time.monotonic()
        if now - self._last_log < self.interval_s or not self.active or not trainer.is_global_zero:
            return
        self._last_log = now
        log.info(self.line(trainer, batch_idx + 1, now - self._epoch_start, outputs))

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.active and trainer.is_global_zero:
            elapsed = time.monotonic() - self._epoch_start
            log.info(f"epoch {trainer.current_epoch + 1}/{trainer.max_epochs} done in {elapsed / 60:.1f} min")

    @staticmethod
    def line(trainer: L.Trainer, done: int, elapsed: float, outputs: Any) -> str:
        """`done` batches of the epoch took `elapsed` seconds; the ETA assumes the same pace."""
        total = trainer.num_training_batches
        text = f"epoch {trainer.current_epoch + 1}/{trainer.max_epochs}: batch {done}"
        if isinstance(total, int) and total > 0:
            left = elapsed / done * (total - done)
            text += f"/{total} ({100 * done / total:.0f} %), {elapsed / 60:.1f} min"
            text += f", ~{left / 60:.1f} min left in the epoch"
        else:  # an iterable without a length
            text += f", {elapsed / 60:.1f} min"
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if loss is not None and hasattr(loss, "item"):
            text += f", train/loss {float(loss.item()):.3f}"
        return text
