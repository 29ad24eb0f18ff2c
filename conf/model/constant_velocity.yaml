# Constant velocity from the last two observed steps; no parameters (run with train=false).
_target_: models.constant_velocity.ConstantVelocity
fut_len: ${data.fut_len}
num_samples: ${data.num_samples}
