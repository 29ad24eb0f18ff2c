# @package _global_
# Trajectron++ on one ETH/UCY fold (pedestrians, single integrator, attention radius 3 m), best-of-20.
# The original: Adam lr 1e-3, decay 0.9999 per iteration, clip by value 1.0, batch 256, 100 epochs.
# python train.py experiment=trajectron_eth data.fold=zara1
defaults:
  # a training recipe: plain (benign) training; robust variants: experiment=rob_ours model=... data=...
  - override /regime: benign
  - override /data: eth_ucy
  - override /model: trajectron
  - override /optim: exponential

data:
  train_rotation_deg: 15  # the original's `augment`: random multiples of 15 degrees
model:
  node_types: [PEDESTRIAN]
  use_map: false
  attention_radius:
    PEDESTRIAN: {PEDESTRIAN: 3.0}
optim:
  lr: 1.0e-3
trainer:
  max_epochs: 100
  gradient_clip_val: 1.0
  gradient_clip_algorithm: value  # the original clips every gradient entry to [-1, 1]
tags: [trajectron, eth_ucy]
# the end-of-run clean-vs-attacked table on the first batches of the test split only (30 PGD steps each)
robustness:
  # no `search`: its dataset-statistics bounds are vehicle statistics and ETH/UCY has pedestrians only
  attacks: [none, search_star, advdo_opt_init]
  max_batches: 10
