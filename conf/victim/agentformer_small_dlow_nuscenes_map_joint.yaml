# @package _global_
# The AgentFormer pilot's other arm: the same release and recipe as agentformer_small_dlow_nuscenes_map,
# but stage 1 is fine-tuned jointly with the DLow Q-net (model.finetune_predictor=true) instead of the
# Q-net alone. A victim of its own so that its grid jobs live apart from the Q-net-only ones:
#   python -m benchmarks.robust_grid --victim agentformer_small_dlow_nuscenes_map_joint --jobs benign:0 rob_ours_tuned:0
defaults:
  - agentformer_small_dlow_nuscenes_map

victim: agentformer_small_dlow_nuscenes_map_joint
model:
  finetune_predictor: true
tags: [agentformer, dlow, nuscenes, map, robust_finetune, joint]
