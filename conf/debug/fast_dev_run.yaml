# @package _global_
# one train/val/test batch, no checkpoints or logs: python train.py debug=fast_dev_run
trainer:
  fast_dev_run: true
data:
  num_train: 64
  num_val: 32
  num_test: 32
