# @package _global_
# Optuna sweep of Rob-ours' clean weight alone (loss = (1 - w) adversarial + w clean), for the robust
# fine-tuning of a released predictor; short trials on part of train:fit, judged on train:tune (never on
# val, the evaluation split):
#   python train.py -m victim=trajectron_nuscenes_map experiment=rob_ours_fast \
#     hparams_search=optuna_clean_weight data.max_train_records=1600
# The objective is val/selection_minADE_5 on train:tune: (clean + the worst of the validation attacks) / 2,
# both over the first regime.val_batches batches.
defaults:
  - optuna_base

hydra:
  callbacks:
    sweep_guard:
      option: optuna_clean_weight
      regime: trainers.regimes.Adversarial
  sweeper:
    n_trials: 8
    sampler:
      n_startup_trials: 4
    params:
      regime.clean_weight: interval(0.0, 0.8)
