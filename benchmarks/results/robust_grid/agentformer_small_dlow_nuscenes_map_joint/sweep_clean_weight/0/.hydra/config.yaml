task_name: train
tags:
- table_c
- rob_ours
- fast
label: Rob-ours-fast
victim: agentformer_small_dlow_nuscenes_map_joint
seed: 0
train: true
test: false
ckpt_path: null
init_ckpt: ${paths.root_dir}/pretrained/agentformer_small_dlow_nuscenes_map.ckpt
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
  bucket_by_agents: true
  train_rotation_deg: null
  max_train_records: 960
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
  _target_: models.dlow.AgentFormerDLow
  predictor_ckpt: null
  num_samples: ${data.num_samples}
  qnet_mlp:
  - 512
  - 256
  kl_weight: 0.1
  kl_clip: 10.0
  diversity_weight: 0.1
  diversity_scale: 2.0
  recon_weight: 5.0
  predictor:
    fut_len: ${data.fut_len}
    num_samples: ${data.num_samples}
    use_map: true
    use_heading: true
    d_model: 64
    ff_dim: 128
    nhead: 4
    num_layers: 1
    dropout: 0.1
    z_dim: 32
    dec_mlp:
    - 128
    - 64
    map_dim: 32
    map_patch_px: 100
    traj_scale: 10.0
    kl_clip: 2.0
    rotate_scenes: true
    ar_detach: true
  finetune_predictor: true
optim:
  lr: 0.00025
  optimizer:
    _target_: torch.optim.Adam
    _partial_: true
    weight_decay: 0.0
  scheduler: null
  interval: epoch
regime:
  _target_: trainers.regimes.Adversarial
  attack_steps: 1
  attack_iterate: last
  clean_weight: 0.43905080314185985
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
  val_batches: 4
  selection: robust
attack:
  _target_: advdo.advdo.AdvDO
  mode: opt_init
  steps: 30
  acc_step: 1.0
  curvature_step: 0.1
  alpha: 0.3
  beta: 0.1
  eps: 1.0
  behaviour: tube
  dyn_terms: []
  gamma: 1.0
  target: all
  kind: ade
  agent: closest
  min_speed: 1.0
  num_frames: 1
  num_samples: ${data.num_samples}
  factor: 5
  bounds: {}
  iterate: best
  seed: 0
  random_start:
  - 1.0
  - 0.05
trainer:
  _target_: lightning.pytorch.Trainer
  default_root_dir: ${paths.output_dir}
  max_epochs: 1
  accelerator: cpu
  devices: 1
  inference_mode: false
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  gradient_clip_algorithm: norm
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
  progress_bar: null
  log_progress:
    _target_: trainers.progress.LogProgress
    interval_s: 300
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: epoch
logger: {}
paths:
  root_dir: ${oc.env:PROJECT_ROOT,.}
  cache_dir: ${oc.env:ADVDO_CACHE_DIR,${paths.root_dir}/.cache}
  output_dir: ${hydra:runtime.output_dir}
