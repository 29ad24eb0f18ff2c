# @package _global_
# Trajectron++ on nuScenes vehicles with maps (the shared data holds vehicles only); val = test split.
# The original's optimiser: Adam lr 3e-3, per-iteration exponential decay 0.9999, gradient clip by value 1.0,
# map encoder lr 8e-4 (model.map_lr), batch 256, 20 epochs. We keep all but the batch (32 scenes ~ 300
# agents per step, close to the original's 256 nodes).
# python train.py experiment=trajectron_nuscenes
defaults:
  # a training recipe: plain (benign) training; robust variants: experiment=rob_ours model=... data=...
  - override /regime: benign
  - override /data: nuscenes
  - override /model: trajectron
  - override /optim: exponential

data:
  train_rotation_deg: 15  # the original's `augment`: random multiples of 15 degrees
  test_split: val
model:
  node_types: [VEHICLE]
optim:
  lr: 3.0e-3
trainer:
  max_epochs: 20
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value  # the original clips every gradient entry to [-1, 1]
tags: [trajectron, nuscenes, map]
# the end-of-run clean-vs-attacked table on the first batches of the test split only (30 PGD steps each)
robustness:
  max_batches: 4
