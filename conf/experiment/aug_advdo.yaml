# @package _global_
# AdvDO as augmentation (the paper's "+aug" row): directional deviations of the histories, model-free.
#   python train.py -m experiment=benign,aug_advdo [model=agentformer_small data=nuscenes data.test_split=val]
defaults:
  - override /regime: augment
label: Aug-AdvDO
tags: [augmentation, aug_advdo]
