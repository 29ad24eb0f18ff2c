# @package _global_
# AgentFormer (small preset) on one ETH/UCY fold, best-of-20, no heading input (as the original).
# python train.py experiment=agentformer_eth data.fold=zara1
defaults:
  # a training recipe: plain (benign) training; robust variants: experiment=rob_ours model=... data=...
  - override /regime: benign
  - override /data: eth_ucy
  - override /model: agentformer_small

model:
  use_heading: false
  use_map: false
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
  max_batches: 10
