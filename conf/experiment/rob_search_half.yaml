# @package _global_
# Rob-search with RobustTraj's hybrid weight: loss = 0.5 x the loss on Zhang et al.'s search examples +
# 0.5 x the clean loss (RobustTraj, Cao et al. CoRL 2022, trains on half clean, half adversarial). Between
# Rob-search (w = 0) and rob_search_tuned (w = 0.79); w is taken from RobustTraj, not tuned on val (on
# train:tune, Trajectron++'s clean cost is +5.8 % at w = 0 and -0.5 % at w = 0.79, so about +1.8 % at 0.5
# if it is linear in w).
#   python -m benchmarks.robust_grid --victim trajectron_nuscenes_map --jobs rob_search_half:0,1 \
#     --attacks none search_star opt_init opt_end adaptive@30
defaults:
  - rob_search

regime:
  clean_weight: 0.5
label: Rob-search-half
tags: [table_c, rob_search, hybrid]
