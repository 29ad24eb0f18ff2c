# @package _global_
# a tiny real run (2 epochs on a few generated scenes): python train.py debug=small
trainer:
  max_epochs: 2
  log_every_n_steps: 1
data:
  num_train: 128
  num_val: 64
  num_test: 64
