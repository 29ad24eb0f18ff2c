# @package _global_
# Rob-search with the clean weight Table C's Rob-ours uses (the train:tune sweep's 0.79, experiment/
# rob_ours_tuned.yaml): loss = 0.21 x the loss on Zhang et al.'s search examples + 0.79 x the clean loss.
# Rob-search (w = 0) removes the most adaptive gain on Trajectron++ but costs +7 % clean; this asks whether
# the hybrid keeps more of that robustness inside the 3 % budget than Rob-ours' does. w is not tuned on
# val: it is the Rob-ours sweep's value, carried over.
#   python -m benchmarks.robust_grid --victim trajectron_nuscenes_map --jobs rob_search_tuned:0,1,2 \
#     --attacks none search_star opt_init opt_end adaptive@30
defaults:
  - rob_search

regime:
  clean_weight: 0.79
label: Rob-search-tuned
tags: [table_c, rob_search, tuned]
