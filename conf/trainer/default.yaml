_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
max_epochs: 10
accelerator: cpu
devices: 1
# attacks run inside validation/test, which needs gradients: never inference mode
inference_mode: false
log_every_n_steps: 10
gradient_clip_val: null
gradient_clip_algorithm: norm  # norm | value (Trajectron++ recipes: value, as the original)
accumulate_grad_batches: 1
precision: 32-true
check_val_every_n_epoch: 1
deterministic: false
num_sanity_val_steps: 1
