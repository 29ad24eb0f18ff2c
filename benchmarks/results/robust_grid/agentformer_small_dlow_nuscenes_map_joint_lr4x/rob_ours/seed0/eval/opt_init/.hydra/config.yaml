task_name: eval
seed: 0
ckpt_path: /work/run/benchmarks/results/robust_grid/agentformer_small_dlow_nuscenes_map_joint_lr4x/rob_ours/seed0/weights.ckpt
device: cpu
attacks:
- opt_init
attack_overrides: {}
eval:
  split: test
  max_batches: null
  figures: 0
  figure_scenes: 4
  progress: false
  records: true
  score_draws: 1
  realism:
    tol: 0.1
    iterations: 30
    factor: 5
  bounds: {}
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
  train_split: train
  val_split: val
  test_split: val
  batch_size: 32
  eval_batch_size: 32
  num_workers: 0
  bucket_by_agents: false
  train_rotation_deg: null
  max_train_records: null
  test_stride: 4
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
  _target_: models.constant_velocity.ConstantVelocity
  fut_len: ${data.fut_len}
  num_samples: ${data.num_samples}
logger: {}
paths:
  root_dir: ${oc.env:PROJECT_ROOT,.}
  cache_dir: ${oc.env:ADVDO_CACHE_DIR,${paths.root_dir}/.cache}
  output_dir: ${hydra:runtime.output_dir}
