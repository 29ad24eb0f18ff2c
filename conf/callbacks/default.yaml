model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  # the regime's selection criterion (regime.selection: clean val/minADE_K or robust val/robust_minADE_K)
  monitor: val/selection_minADE_${data.num_samples}
  mode: min
  save_top_k: 1
  auto_insert_metric_name: false
# checkpoints/last.ckpt after every epoch, to resume from (`ckpt_path=<run>/checkpoints/last.ckpt`).
# Not model_checkpoint's save_last: that one writes last.ckpt only in epochs that improve the monitored
# metric, so a resumed run would repeat every epoch since the best one.
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  monitor: null
  save_top_k: 1
  enable_version_counter: false
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
# where the output is not a terminal (nohup, a cluster job, benchmarks.robust_grid's job.log) the bar
# draws nothing until the epoch ends: log the batch count, elapsed time, ETA and loss every interval_s
log_progress:
  _target_: trainers.progress.LogProgress
  interval_s: 300
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
