# @package _global_
# The AgentFormer pilot's third arm: the joint arm (stage 1 and the DLow Q-net fine-tuned together) at 4x
# the fine-tuning rate, 1e-3, the rate the Trajectron++ victim fine-tunes at. At 2.5e-4 neither arm's
# Rob-ours (tuned) removed any Opt-init gain (docs/results.md), so this arm asks whether one pass moves
# the weights too little:
#   python -m benchmarks.robust_grid --victim agentformer_small_dlow_nuscenes_map_joint_lr4x --jobs benign:0 rob_ours:0
defaults:
  - agentformer_small_dlow_nuscenes_map_joint

victim: agentformer_small_dlow_nuscenes_map_joint_lr4x
optim:
  lr: 1.0e-3
tags: [agentformer, dlow, nuscenes, map, robust_finetune, joint, lr4x]
