# @package _global_
# python eval.py [ckpt_path=...] [data=...] [attacks=[none,opt_init,...]] [key=value ...]; see docs/eval.md.
defaults:
  - _self_
  - data: synthetic
  # used only without ckpt_path (a checkpoint stores its own model config)
  - model: constant_velocity
  # optional single attack, tuned with ordinary overrides (attack.steps=10); replaces `attacks`
  - attack: null
  # optional test-time defence around the predictor (docs/defences.md): randomized_smoothing,
  # trajectory_smoothing
  - defence: null
  - logger: tensorboard
  - paths: default

task_name: eval
seed: 0
# TrajectoryModule checkpoint (e.g. <train run dir>/checkpoints/last.ckpt); null: build `model` untrained
ckpt_path: null
device: cpu
# rows of the table: none, search, search_star, opt_end, opt_init, sequential, or file names of conf/attack
attacks: [none, search, search_star, opt_end, opt_init]
# per-row config changes, e.g. +attack_overrides.opt_init.steps=10
attack_overrides: {}

eval:
  # the datamodule split scored: test (nuScenes: data.test_split=val) or val
  split: test
  # only the first batches of the split (quick checks); null: all
  max_batches: null
  # PNG figures per attack (also in TensorBoard), scenes per figure
  figures: 3
  figure_scenes: 4
  # a progress bar on a terminal; otherwise (nohup, a scheduler, a log file) a log line every
  # progress_interval_s seconds: batch i/N, elapsed, ~minutes left
  progress: true
  progress_interval_s: 300
  # records.json: one row per attacked scene (scene, frame, agents, metric sums) for intervals by a
  # bootstrap over scenes (trainers.bootstrap; benchmarks.robust_grid)
  records: false
  # latent draws per scored prediction (D forwards of K samples), every prediction metric averaged over
  # them: less sampling noise in minADE_K & co. at D x the scoring forwards (the attacks are unchanged)
  score_draws: 1
  # violation rate: bounded dense fit (advdo.realism.violation_rate) under the hard bounds
  realism:
    tol: 0.1
    iterations: 30
    factor: 5
  # overrides of advdo.bounds.PhysicalBounds (hard: acc_min, acc_max, curvature_max, speed_max)
  bounds: {}

hydra:
  run:
    dir: outputs/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
