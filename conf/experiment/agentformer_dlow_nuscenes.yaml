# @package _global_
# AgentFormer stage 2 (DLow) on nuScenes with maps: the 5-sample model the AdvDO paper attacks. The
# stage-1 weights stay frozen; only the Q-net trains (lr 1e-3 halved every 2 epochs, 4 epochs: about
# 15 min on 2 CPU cores; docs/results.md).
#   python train.py experiment=agentformer_dlow_nuscenes model.predictor_ckpt=<stage-1 run>/checkpoints/<best>.ckpt
defaults:
  - agentformer_nuscenes
  - override /model: agentformer_dlow

trainer:
  max_epochs: 4
tags: [agentformer, dlow, nuscenes, map]
