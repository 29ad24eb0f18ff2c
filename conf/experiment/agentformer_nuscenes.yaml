# @package _global_
# AgentFormer stage 1 (small CPU preset) on nuScenes with maps; the shared data has no test folder, so the
# val split is also the test split.  python train.py experiment=agentformer_nuscenes
# Stage 2 (DLow, the model the paper attacks): experiment=agentformer_dlow_nuscenes.
# Full size: model=agentformer (a GPU job). Learning rate retuned for 32 scenes per step (the original:
# 1e-4, one scene per step, StepLR(10, 0.5) over 100 epochs): 1e-3 halved every 2 epochs, 10 epochs
# (about 35 min on 2 CPU cores; docs/results.md).
defaults:
  # a training recipe: plain (benign) training; robust variants: experiment=rob_ours model=... data=...
  - override /regime: benign
  - override /data: nuscenes
  - override /model: agentformer_small

data:
  test_split: val
  use_maps: true
  # batches of similar agent counts: less padding per step
  bucket_by_agents: true
optim:
  lr: 1.0e-3
  scheduler:
    step_size: 2
    gamma: 0.5
trainer:
  max_epochs: 10
  gradient_clip_val: 1.0
tags: [agentformer, nuscenes, map]
# the end-of-run clean-vs-attacked table on the first batches of the test split only (30 PGD steps each)
robustness:
  max_batches: 10
