name: optuna
best_params:
  regime.clean_weight: 0.7889003413043291
best_value: 3.2390494346618652
