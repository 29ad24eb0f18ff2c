# @package _global_
# The AgentFormer pilot's fourth arm: the joint arm (stage 1 and the DLow Q-net fine-tuned together) at 2x
# the fine-tuning rate, 5e-4. At 2.5e-4 Rob-ours (tuned) removed no Opt-init gain; at 1e-3 (the lr4x arm)
# the Benign control lost 17 % clean minADE_5 (docs/results.md). This arm asks whether a rate between the
# two moves the weights enough for robustness at an affordable clean cost:
#   python -m benchmarks.robust_grid --victim agentformer_small_dlow_nuscenes_map_joint_lr2x --jobs benign:0 rob_ours_tuned:0
defaults:
  - agentformer_small_dlow_nuscenes_map_joint

victim: agentformer_small_dlow_nuscenes_map_joint_lr2x
optim:
  lr: 5.0e-4
tags: [agentformer, dlow, nuscenes, map, robust_finetune, joint, lr2x]
