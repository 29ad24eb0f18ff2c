# @package _global_
# A RobustTraj-style recipe (Cao et al., CoRL 2022): Rob-ours with a hybrid loss (half clean, half
# adversarial), a deterministic attack path (the same latent draws at every PGD step) and a TRADES-style
# consistency term between the clean and the adversarial predictions (docs/robust_training.md).
defaults:
  - rob_ours

regime:
  clean_weight: 0.5
  consistency_weight: 1.0
  deterministic_attack: true
label: RobustTraj-style
tags: [table_c, robusttraj]
