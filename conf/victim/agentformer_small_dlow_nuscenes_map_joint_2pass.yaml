# @package _global_
# The AgentFormer pilot's fifth arm: the joint arm (stage 1 and the DLow Q-net fine-tuned together) at the
# pilot's rate, 2.5e-4, for two passes over train:fit instead of one. One pass of adversarial-only training
# took 11 % off the loss excess the attack adds, against 50 % on Trajectron++ (docs/results.md, seventh
# piece): this arm asks whether more steps at a rate the release tolerates fit the examples. Every row of
# the arm, the Benign control too, trains the same 2 x 319 steps; a job is two epochs, so it can be
# stopped after the first and resumed:
#   python -m benchmarks.robust_grid --victim agentformer_small_dlow_nuscenes_map_joint_2pass --jobs benign:0 rob_ours_tuned:0
defaults:
  - agentformer_small_dlow_nuscenes_map_joint

victim: agentformer_small_dlow_nuscenes_map_joint_2pass
trainer:
  max_epochs: 2
tags: [agentformer, dlow, nuscenes, map, robust_finetune, joint, 2pass]
