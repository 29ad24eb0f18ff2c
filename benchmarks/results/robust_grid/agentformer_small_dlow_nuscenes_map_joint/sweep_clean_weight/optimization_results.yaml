name: optuna
best_params:
  regime.clean_weight: 0.4822107008573151
best_value: 2.5687756538391113
