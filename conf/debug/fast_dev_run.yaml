# @package _global_
# one train/val/test batch through every code path (validation and test attacks with few steps), no
# checkpoints or logs: python train.py debug=fast_dev_run
trainer:
  fast_dev_run: true
data:
  num_train: 64
  num_val: 32
  num_test: 32
regime:
  val_attack_steps: 1
  val_batches: 1
robustness:
  steps: 2
  max_batches: 1
