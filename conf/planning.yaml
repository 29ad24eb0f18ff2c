# @package _global_
# python -m benchmarks.planning ckpt_path=... data=nuscenes data.test_split=val [planner=mpc] [loop=closed]
#     [attacks=[none,opt_init,sequential]] [num_scenes=150]; see docs/planners.md.
defaults:
  - _self_
  - data: nuscenes
  # used only without ckpt_path (a checkpoint stores its own model config)
  - model: constant_velocity
  # optional single planner (planner=mpc); replaces `planners`
  - planner: null
  - logger: tensorboard
  - paths: default

task_name: planning
seed: 0
# the predictor the planners use (TrajectoryModule checkpoint or pretrained/)
ckpt_path: null
device: cpu
# files of conf/planner
planners: [rule_based, mpc]
# open (one plan, executed) and/or closed (replan every data.dt); a single name or a list
loop: [open, closed]
# none runs in both loops; single-frame attacks (opt_init, ...) attack the open loop's prediction,
# consecutive-frame attacks (sequential, num_frames = L_p) the closed loop's first L_p predictions
attacks: [none, opt_init, sequential]
# per-attack config changes, e.g. +attack_overrides.sequential.steps=10
attack_overrides: {}
# L_p: consecutive predictions under attack in the closed loop (the history is extended by L_p - 1)
num_frames: 6
# scenarios of the split (deterministic selection, docs/planners.md)
num_scenes: 150
# frames between the current frames of two scenarios of one nuScenes scene (6 = 3 s)
scene_separation: 6
# PNG + TensorBoard figures of the first collisions (and off-road events) of every run
figures: 2

eval:
  # the split: test (nuScenes: data.test_split=val) or val
  split: test

hydra:
  run:
    dir: outputs/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
