# @package _global_
# rob_ours_sparse with the fast training attack of rob_ours_fast (a random start and one sign step of 10x
# the step size): the hybrid loss of rob_ours_tuned in expectation over batches, at one attack step on
# 21 % of them. Adopted only after the parity pilot against rob_ours_tuned (docs/robust_training.md).
#   python train.py victim=agentformer_small_dlow_nuscenes_map experiment=rob_ours_sparse_fast seed=0
defaults:
  - rob_ours_fast

regime:
  clean_weight: 0.0
  adv_fraction: 0.21  # 1 - rob_ours_tuned's clean weight
label: Rob-ours-sparse-fast
tags: [table_c, rob_ours, sparse, fast]
