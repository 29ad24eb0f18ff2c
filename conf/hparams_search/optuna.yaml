# @package _global_
# Optuna sweep of Rob-ours (regime=adversarial with an AdvDO attack, the default run):
#   python train.py -m hparams_search=optuna [experiment=rob_ours] [hydra.sweeper.n_trials=20]
# The objective is optimized_metric at the trial's selected checkpoint: val/selection_minADE_K, for the
# adversarial regime (regime.selection=robust) (clean + worst attacked val minADE_K) / 2 over the first
# regime.val_batches batches, the attacks being regime.val_attacks with regime.val_attack_steps steps. Other regimes have their own options (optuna_search, optuna_augment, optuna_benign); a mismatch is refused before any trial.
defaults:
  - optuna_base

hydra:
  callbacks:
    sweep_guard:
      option: optuna
      regime: trainers.regimes.Adversarial
      attack: advdo.advdo.AdvDO
  sweeper:
    params:
      regime.clean_weight: interval(0.0, 0.8)
      regime.attack_steps: int(interval(1, 9))  # 1..9, both ends included
      attack.beta: interval(0.0, 0.5)
      optim.lr: tag(log, interval(1e-4, 1e-2))
