# @package _global_
# Rob-ours with directional augmentation: each training batch is augmented (AdvDO as a model-free data
# generator, regime/augment.yaml's augmenter) and then attacked by AdvDO Opt-init. Rob-ours is the adopted
# recipe (experiment/rob_ours_tuned.yaml: PGD-10, the swept clean weight), so this row differs from it by
# the augmentation alone.
#   python train.py victim=trajectron_nuscenes_map experiment=rob_ours_aug seed=0
defaults:
  - rob_ours_tuned
regime:
  aug_prob: 0.5
  augmenter:
    _target_: advdo.augment.DirectionalAugment
    steps: 10
    gamma: 0.3
    dyn_weight: 1.0
    acc_step: 0.1
    curvature_step: 0.01
    mode: opt_end
    factor: 5
    bounds: {}
label: Rob-ours+aug
tags: [table_c, rob_ours_aug]
