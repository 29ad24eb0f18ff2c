# @package _global_
# Robust fine-tuning of the released Trajectron++ (map, vehicles): model + data + optimiser of its recipe
# (experiment/trajectron_nuscenes.yaml), started from pretrained/trajectron_nuscenes_map.ckpt. A victim
# composes with a Table C row (experiment=benign|rob_ours|...), which picks the regime:
#   python train.py victim=trajectron_nuscenes_map experiment=rob_ours seed=0
# Every row trains for the same optimizer steps (one pass over train:fit, 90 % of train) and is
# validated on train:tune; val (the evaluation split) is never seen during training or tuning.
defaults:
  - override /data: nuscenes
  - override /model: trajectron
  - override /optim: exponential

victim: trajectron_nuscenes_map
init_ckpt: ${paths.root_dir}/pretrained/trajectron_nuscenes_map.ckpt
data:
  train_split: train:fit
  val_split: train:tune
  test_split: val
  train_rotation_deg: 15
model:
  node_types: [VEHICLE]
optim:
  lr: 1.0e-3  # fine-tuning: a third of the recipe's starting rate, per-iteration decay as in the recipe
trainer:
  max_epochs: 1
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value
test: false
robustness:
  attacks: []
tags: [trajectron, nuscenes, map, robust_finetune]
