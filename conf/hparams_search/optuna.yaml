# @package _global_
# Optuna (TPE) sweep of robust training: python train.py -m hparams_search=optuna [hydra.sweeper.n_trials=20]
# Needs the `sweep` extra (pip install -e ".[sweep]": hydra-optuna-sweeper). Each trial is one job dir under
# hydra.sweep.dir; the sweeper writes optimization_results.yaml (best params and value) there at the end.
# The objective is what train.py returns: optimized_metric after the trial's last validation epoch, i.e. the
# minADE_5 of the validation split attacked by AdvDO Opt-init with regime.val_attack_steps steps.
defaults:
  - override /regime: adversarial
  - override /hydra/sweeper: optuna

optimized_metric: val_adv/advdo_opt_init/minADE_${data.num_samples}

hydra:
  mode: MULTIRUN
  callbacks:
    # sweep_summary.md / .json in the sweep dir: every trial's overrides and objective
    sweep_summary:
      _target_: train.SweepSummary
  sweeper:
    _target_: hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper
    # a database URL (e.g. sqlite:///sweep.db) makes the study resumable and shareable between workers
    storage: null
    study_name: robust_training
    n_jobs: 1
    direction: minimize
    n_trials: 20
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
      n_startup_trials: 5
    params:
      regime.clean_weight: interval(0.0, 0.8)
      regime.attack_steps: range(1, 10)
      attack.beta: interval(0.0, 0.5)
      optim.lr: tag(log, interval(1e-4, 1e-2))
