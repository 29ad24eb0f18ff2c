# Adaptive evaluation (advdo/adaptive.py): per scene the worst of the candidates below, each scored on
# latent draws that no candidate attacked with (selection_draws) and that the evaluation does not use.
#   python eval.py ckpt_path=... data=nuscenes data.test_split=val 'attacks=[none,opt_init,adaptive]'
# Cost: 3 x 4 x 100 = 1,200 PGD steps of predictor forward + input backward per batch (+ 8 forwards of the
# random search), about 40 30-step attacks; use eval.max_batches for a fixed subset.
_target_: advdo.adaptive.Adaptive
selection_draws: 2   # latent draws averaged to score each candidate
steps: null          # a number: the PGD steps of every gradient candidate (adaptive@30 in benchmarks.robust_grid)
num_samples: ${data.num_samples}
seed: 0
candidates:
  opt_init:            # from the original, then 3 random starts inside the bounds and the tube
    restarts: 4
    attack: &advdo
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
      num_samples: ${data.num_samples}
      factor: 5
      iterate: best
      seed: 0
      random_start: [1.0, 0.05]  # half-widths: m/s^2, 1/m
      eot: 1
  opt_end:
    restarts: 4
    attack:
      <<: *advdo
      mode: opt_end
  opt_init_eot:        # expectation over 4 latent draws per step
    restarts: 1
    attack:
      <<: *advdo
      eot: 4
  random_search:       # gradient-free: 8 random feasible points inside the bounds and the tube, no PGD
    restarts: 9        # (restart 0 is the unmodified input), so masked gradients cannot hide a weakness
    attack:
      <<: *advdo
      steps: 0
