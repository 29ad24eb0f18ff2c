# Test-time trajectory smoothing (Zhang et al., CVPR 2022; models/defence.py, docs/defences.md): every fully
# observed history gets the 3-point moving average over time (oldest and current step kept).
#   python eval.py ckpt_path=... defence=trajectory_smoothing
_target_: models.defence.TrajectorySmoothing
# null: smooth every fully observed agent (their --smooth 2); a number: only agents whose acceleration
# variance score exceeds it (their --smooth 3 with detection; their ApolloScape value 0.02)
detect_threshold: null
