# @package _global_
# Table C, "Rob-ours" as adopted for the robust fine-tuning of the released predictors: the paper's
# Rob-ours (PGD-10 on AdvDO Opt-init) with the clean weight the Optuna sweep chose on train:tune
# (hparams_search=optuna_clean_weight, Trajectron++ with map, 2026-12-18: best 0.789 of 8 trials; the
# paper trains on adversarial examples only, experiment=rob_ours). Loss = (1 - w) adversarial + w clean.
#   python train.py victim=trajectron_nuscenes_map experiment=rob_ours_tuned seed=0
defaults:
  - rob_ours

regime:
  clean_weight: 0.79
label: Rob-ours-tuned
tags: [table_c, rob_ours, tuned]
