# @package _global_
# Table C, "Rob-ours" at a fraction of its cost: rob_ours_tuned's hybrid loss (1 - w) adversarial + w clean,
# w = 0.79, taken in expectation over batches instead of inside every batch. PGD-10 attacks a stratified
# 21 % (= 1 - w) of each epoch's batches and trains on them adversarially; the other 79 % take the clean
# loss and no attack. The expected gradient is the hybrid's; a step costs a benign step on 79 % of the
# batches. Adopted over rob_ours_tuned only after the parity pilot (docs/robust_training.md).
#   python train.py victim=trajectron_nuscenes_map experiment=rob_ours_sparse seed=0
defaults:
  - rob_ours

regime:
  clean_weight: 0.0
  adv_fraction: 0.21  # 1 - rob_ours_tuned's clean weight
label: Rob-ours-sparse
tags: [table_c, rob_ours, sparse]
