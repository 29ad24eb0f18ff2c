# @package _global_
# AgentFormer (small preset) on one ETH/UCY fold, best-of-20, no heading input (as the original).
# python train.py experiment=agentformer_eth data.fold=zara1
defaults:
  # a training recipe: plain (benign) training; robust variants: experiment=rob_ours model=... data=...
  - override /regime: benign
  - override /data: eth_ucy
  - override /model: agentformer_small

# Memory: attention is B x K x (N x T)^2 per layer, and the univ scenes (in every fold's training split
# but univ's, and in univ's test split) hold up to 57 pedestrians: 32 such scenes x 20 samples exceed a
# 24 GB machine. Buckets of similar agent counts and 8 scenes per batch keep the largest batch at a few GB.
data:
  batch_size: 8
  eval_batch_size: 8
  bucket_by_agents: true
model:
  use_heading: false
  use_map: false
  # per fold, as the original's cfg/eth_ucy/<fold>/<fold>_agentformer_pre.yml
  traj_scale: ${agentformer_eth_folds.${data.fold}.traj_scale}
  scene_orig_all_past: ${agentformer_eth_folds.${data.fold}.scene_orig_all_past}
agentformer_eth_folds:
  eth: {traj_scale: 2.0, scene_orig_all_past: true}
  hotel: {traj_scale: 1.0, scene_orig_all_past: true}
  univ: {traj_scale: 1.0, scene_orig_all_past: true}
  zara1: {traj_scale: 1.0, scene_orig_all_past: false}
  zara2: {traj_scale: 1.0, scene_orig_all_past: true}
optim:
  lr: 1.0e-3
  scheduler:
    step_size: 10
    gamma: 0.5
trainer:
  max_epochs: 30
  gradient_clip_val: 1.0
tags: [agentformer, eth_ucy]
# the end-of-run clean-vs-attacked table on the first batches of the test split only (30 PGD steps each)
robustness:
  # no `search`: its dataset-statistics bounds are vehicle statistics and ETH/UCY has pedestrians only
  attacks: [none, search_star, advdo_opt_init]
  max_batches: 10
