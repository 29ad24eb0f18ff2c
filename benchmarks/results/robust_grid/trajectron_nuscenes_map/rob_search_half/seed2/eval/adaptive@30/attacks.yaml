adaptive:
  _target_: advdo.adaptive.Adaptive
  selection_draws: 2
  steps: 30
  num_samples: 5
  seed: 0
  candidates:
    opt_init:
      restarts: 4
      attack:
        _target_: advdo.advdo.AdvDO
        mode: opt_init
        steps: 100
        acc_step: 0.1
        curvature_step: 0.01
        alpha: 0.3
        beta: 0.1
        eps: 1.0
        behaviour: tube
        target: all
        kind: ade
        agent: closest
        min_speed: 1.0
        num_samples: 5
        factor: 5
        iterate: best
        seed: 0
        random_start:
        - 1.0
        - 0.05
        eot: 1
    opt_end:
      restarts: 4
      attack:
        _target_: advdo.advdo.AdvDO
        mode: opt_end
        steps: 100
        acc_step: 0.1
        curvature_step: 0.01
        alpha: 0.3
        beta: 0.1
        eps: 1.0
        behaviour: tube
        target: all
        kind: ade
        agent: closest
        min_speed: 1.0
        num_samples: 5
        factor: 5
        iterate: best
        seed: 0
        random_start:
        - 1.0
        - 0.05
        eot: 1
    opt_init_eot:
      restarts: 1
      attack:
        _target_: advdo.advdo.AdvDO
        mode: opt_init
        steps: 100
        acc_step: 0.1
        curvature_step: 0.01
        alpha: 0.3
        beta: 0.1
        eps: 1.0
        behaviour: tube
        target: all
        kind: ade
        agent: closest
        min_speed: 1.0
        num_samples: 5
        factor: 5
        iterate: best
        seed: 0
        random_start:
        - 1.0
        - 0.05
        eot: 4
    random_search:
      restarts: 9
      attack:
        _target_: advdo.advdo.AdvDO
        mode: opt_init
        steps: 0
        acc_step: 0.1
        curvature_step: 0.01
        alpha: 0.3
        beta: 0.1
        eps: 1.0
        behaviour: tube
        target: all
        kind: ade
        agent: closest
        min_speed: 1.0
        num_samples: 5
        factor: 5
        iterate: best
        seed: 0
        random_start:
        - 1.0
        - 0.05
        eot: 1
