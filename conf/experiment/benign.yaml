# @package _global_
# Table C, "Benign": plain training, validated and tested under the same attacks as the robust models.
#   python train.py -m experiment=benign,rob_search,rob_ours                      (the generator)
#   python train.py -m experiment=benign,rob_search,rob_ours model=agentformer_small data=nuscenes \
#     data.test_split=val                                                         (nuScenes)
#   python -m benchmarks.table_c <multirun dir>                                   (the table)
defaults:
  - override /regime: benign
regime:
  # validated under the same attacks as the robust regimes
  val_attacks: [advdo_opt_init, search]
label: Benign
tags: [table_c, benign]
