# Adam with a per-iteration exponential learning-rate decay (Trajectron++'s schedule).
lr: 3.0e-3
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  weight_decay: 0.0
scheduler:
  _target_: torch.optim.lr_scheduler.ExponentialLR
  _partial_: true
  gamma: 0.9999
interval: step
