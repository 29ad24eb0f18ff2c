# @package _global_
# Table C, "Rob-ours" with the fast training attack: a random start inside the bounds and the eps-tube,
# then ONE sign step of 10x the PGD step size (FGSM with a random start; Wong et al. 2020, "Fast is
# better than free"). Adopted for Rob-ours only after the parity pilot against PGD-10 (docs/robust_training.md).
defaults:
  - rob_ours

regime:
  attack_steps: 1
attack:
  random_start: [1.0, 0.05]  # half-widths: m/s^2, 1/m (the adaptive evaluation's)
  acc_step: 1.0              # 10x advdo_opt_init's 0.1 m/s^2
  curvature_step: 0.1        # 10x its 0.01 1/m
label: Rob-ours-fast
tags: [table_c, rob_ours, fast]
