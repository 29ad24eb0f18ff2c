task_name: train
tags:
- table_c
- rob_search
label: Rob-search
victim: trajectron_nuscenes_map
seed: 1
train: true
test: false
ckpt_path: null
init_ckpt: ${paths.root_dir}/pretrained/trajectron_nuscenes_map.ckpt
optimized_metric: val/selection_minADE_${data.num_samples}
robustness:
  attacks: []
  steps: null
  max_batches: null
data:
  name: nuscenes
  root: ${oc.env:ADVDO_DATA_ROOT,datasets}
  hist_len: 4
  fut_len: 12
  dt: 0.5
  num_samples: 5
  min_history: 2
  use_maps: true
  has_maps: ${data.use_maps}
  train_split: train:fit
  val_split: train:tune
  test_split: val
  batch_size: 32
  eval_batch_size: 32
  num_workers: 0
  bucket_by_agents: false
  train_rotation_deg: 15
  max_train_records: null
  test_stride: 1
  source:
    _target_: data.nuscenes.NuScenesSource
    root: ${data.root}
    hist_len: ${data.hist_len}
    fut_len: ${data.fut_len}
    dt: ${data.dt}
    min_history: ${data.min_history}
    use_maps: ${data.use_maps}
    splits:
      train: ${data.train_split}
      val: ${data.val_split}
      test: ${data.test_split}
model:
  _target_: models.trajectron.Trajectron
  fut_len: ${data.fut_len}
  num_samples: ${data.num_samples}
  use_map: ${data.has_maps}
  node_types:
  - VEHICLE
  attention_radius:
    VEHICLE:
      VEHICLE: 30.0
      PEDESTRIAN: 20.0
    PEDESTRIAN:
      VEHICLE: 20.0
      PEDESTRIAN: 10.0
  map_lr: 0.0008
  log_likelihood_clip: 6.0
  kl_floor: 0.07
  kl_weight: 100.0
  kl_crossover: 400.0
optim:
  lr: 0.001
  optimizer:
    _target_: torch.optim.Adam
    _partial_: true
    weight_decay: 0.0
  scheduler:
    _target_: torch.optim.lr_scheduler.ExponentialLR
    _partial_: true
    gamma: 0.9999
  interval: step
regime:
  _target_: trainers.regimes.Adversarial
  attack_steps: 10
  attack_iterate: last
  clean_weight: 0.0
  adv_fraction: 1.0
  clean_weight_start: null
  schedule_epochs: 0
  consistency_weight: 0.0
  augmenter: null
  aug_prob: 0.5
  curriculum: null
  deterministic_attack: false
  val_attacks:
  - advdo_opt_init
  - search
  val_attack_steps: 5
  val_batches: 8
  selection: robust
attack:
  _target_: advdo.search.Search
  bounds: stats
  stats: ???
  steps: 30
  step_size: 0.05
  max_offset: 1.0
  shrink: 0.01
  target: all
  kind: ade
  agent: closest
  min_speed: 1.0
  physical: {}
  num_samples: ${data.num_samples}
  iterate: best
  fixed_current: false
  seed: 0
trainer:
  _target_: lightning.pytorch.Trainer
  default_root_dir: ${paths.output_dir}
  max_epochs: 1
  accelerator: cpu
  devices: 1
  inference_mode: false
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value
  accumulate_grad_batches: 1
  precision: 32-true
  check_val_every_n_epoch: 1
  deterministic: false
  num_sanity_val_steps: 1
callbacks:
  model_checkpoint:
    _target_: lightning.pytorch.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: epoch_{epoch:03d}
    monitor: val/selection_minADE_${data.num_samples}
    mode: min
    save_top_k: 1
    auto_insert_metric_name: false
  last_checkpoint:
    _target_: lightning.pytorch.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: last
    monitor: null
    save_top_k: 1
    enable_version_counter: false
  progress_bar:
    _target_: lightning.pytorch.callbacks.RichProgressBar
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: epoch
logger: {}
paths:
  root_dir: ${oc.env:PROJECT_ROOT,.}
  cache_dir: ${oc.env:ADVDO_CACHE_DIR,${paths.root_dir}/.cache}
  output_dir: ${hydra:runtime.output_dir}
