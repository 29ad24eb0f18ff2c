# search*: the same search with physical bounds (acceleration and curvature, not heading change).
_target_: advdo.attacks.Search
bounds: physical
steps: 30
step_size: 0.05
max_offset: 1.0
shrink: 0.01
target: all
kind: ade
agent: closest
min_speed: 1.0
num_samples: ${data.num_samples}
physical:
  acc_min: -4.0
  acc_max: 2.0
  curvature_max: 0.2
iterate: best        # best: lowest attack loss over the input and every iterate | last: final iterate
fixed_current: false # true: the current position and heading stay (like Opt-end)
seed: 0
