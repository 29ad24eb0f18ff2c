# @package _global_
# AgentFormer stage 2 (DLow) on nuScenes with maps: the 5-sample model the AdvDO paper attacks. The
# stage-1 weights stay frozen; only the Q-net trains (lr 1e-3 halved every 2 epochs, 4 epochs: about
# 15 min on 2 CPU cores; docs/results.md). Diversity weight 0.1 (model default 1.0), chosen on a part of
# train held out for tuning (data.train_split=train:fit data.val_split=train:tune): minADE_5 2.513 vs 2.512
# (1.0) and 2.537 (0.0), the lowest off-road rate (ORR_5 32.4 % vs 33.7 / 33.4 %; docs/results.md).
#   python train.py experiment=agentformer_dlow_nuscenes model.predictor_ckpt=<stage-1 run>/checkpoints/<best>.ckpt
defaults:
  - agentformer_nuscenes
  - override /model: agentformer_dlow

model:
  diversity_weight: 0.1
trainer:
  max_epochs: 4
tags: [agentformer, dlow, nuscenes, map]
