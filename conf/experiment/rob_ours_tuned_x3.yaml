# @package _global_
# Rob-ours (tuned) with the training attack's PGD step sizes tripled (0.3 m/s^2, 0.03 1/m): same cost as
# rob_ours_tuned. On 4 train:fit batches of the released Trajectron++ (docs/results.md, "attack strength"),
# PGD-10 at the evaluation step size reaches 76 % of the 30-step Opt-init gain and PGD-10 at 3x all of it;
# on the released AgentFormer PGD-10 already reaches 98 %. Whether the stronger training attack buys
# robustness is the Trajectron++ pilot:
#   python -m benchmarks.robust_grid --victim trajectron_nuscenes_map --jobs rob_ours_tuned_x3:0
defaults:
  - rob_ours_tuned

attack:
  acc_step: 0.3        # 3x advdo_opt_init's 0.1 m/s^2
  curvature_step: 0.03 # 3x its 0.01 1/m
label: Rob-ours-tuned-x3
tags: [table_c, rob_ours, tuned, x3]
