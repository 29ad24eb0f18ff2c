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


def without_terminal() -> bool:
    """True under nohup, a scheduler or a log file: a progress bar would draw nothing useful there."""
    return not sys.stderr.isatty()


def batches_done(done: int, total: int | None, elapsed: float, whole: str) -> str:
    """'batch 120/319 (38 %), 7.5 min, ~12.4 min left in <whole>': `done` batches took `elapsed`
    seconds, and the rest is assumed to go at the same pace (no total: no ETA)."""
    if total is None or total <= 0:
        return f"batch {done}, {elapsed / 60:.1f} min"
    left = elapsed / done * (total - done)
    return (
        f"batch {done}/{total} ({100 * done / total:.0f} %), {elapsed / 60:.1f} min, "
        f"~{left / 60:.1f} min left in {whole}"
    )


class LogLines:
    """The evaluation's counterpart of LogProgress: `advance()` after every batch logs a progress line
    at most every `interval_s` seconds, and the last batch always."""

    def __init__(self, description: str, total: int | None, interval_s: float) -> None:
        if interval_s < 0:
            raise ValueError(f"eval.progress_interval_s must be >= 0, got {interval_s}")
        self.description, self.total, self.interval_s = description, total, interval_s
        self.done = 0
        self._start = self._last_log = time.monotonic()

    def advance(self) -> None:
        self.done += 1
        now = time.monotonic()
        if now - self._last_log < self.interval_s and self.done != self.total:
            return
        self._last_log = now
        log.info(f"{self.description}: {batches_done(self.done, self.total, now - self._start, 'the run')}")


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
        return without_terminal()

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
        text = f"epoch {trainer.current_epoch + 1}/{trainer.max_epochs}: "
        text += batches_done(done, total if isinstance(total, int) else None, elapsed, "the epoch")
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if loss is not None and hasattr(loss, "item"):
            text += f", train/loss {float(loss.item()):.3f}"
        return text
