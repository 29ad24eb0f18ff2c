# optimiser and learning-rate schedule of TrajectoryModule.configure_optimizers
lr: 1e-3
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  weight_decay: 0.0
scheduler:
  _target_: torch.optim.lr_scheduler.StepLR
  _partial_: true
  step_size: 10
  gamma: 0.5
# 'epoch' or 'step': how often the scheduler steps
interval: epoch
