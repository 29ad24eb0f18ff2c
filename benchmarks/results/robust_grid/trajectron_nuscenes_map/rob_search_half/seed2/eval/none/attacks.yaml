none:
  _target_: advdo.scenes.NoAttack
  agent: closest
  min_speed: 1.0
  bounds: {}
  seed: 0
