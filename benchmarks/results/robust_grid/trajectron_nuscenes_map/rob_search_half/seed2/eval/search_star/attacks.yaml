search_star:
  _target_: advdo.search.Search
  bounds: physical
  steps: 30
  step_size: 0.05
  max_offset: 1.0
  shrink: 0.01
  target: all
  kind: ade
  agent: closest
  min_speed: 1.0
  num_samples: 5
  physical: {}
  iterate: best
  fixed_current: false
  seed: 0
