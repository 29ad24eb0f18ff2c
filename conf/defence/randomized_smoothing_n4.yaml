# Randomized smoothing with N = 4 copies per call instead of Schumann et al.'s 20: the CPU-affordable
# variant the robust-training grid evaluates on nuScenes (an attack through the defence costs N plain
# ones). Fewer copies average less noise out, so it is a weaker smoother at the same sigma:
#   python -m benchmarks.robust_grid --victim trajectron_nuscenes_map \
#       --jobs benign+randomized_smoothing_n4@0.25:0 --attacks none opt_init
defaults:
  - randomized_smoothing
  - _self_

copies: 4
