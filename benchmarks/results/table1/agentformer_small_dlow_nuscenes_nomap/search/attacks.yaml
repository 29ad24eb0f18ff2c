search:
  _target_: advdo.search.Search
  bounds: stats
  stats: .cache/bounds-nuscenes-3dd5f2526da2.json
  steps: 30
  step_size: 0.05
  max_offset: 1.0
  shrink: 0.01
  target: all
  kind: ade
  agent: closest
  min_speed: 1.0
  physical: {}
  num_samples: 5
  iterate: best
  fixed_current: false
  seed: 0
