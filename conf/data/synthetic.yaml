# Built-in scene generator: no files needed, deterministic by seed (the default).
name: synthetic
hist_len: 4
fut_len: 12
dt: 0.5
num_samples: 5
use_maps: true
has_maps: ${data.use_maps}
num_train: 2000
num_val: 200
num_test: 200
batch_size: 32
eval_batch_size: 64
num_workers: 0
bucket_by_agents: false
train_rotation_deg: null  # training scenes turned by a random multiple of this (degrees); Trajectron++: 15
max_train_records: null
# every k-th record of each scene of the test split (1: all)
test_stride: 1
source:
  _target_: data.synthetic.SyntheticSource
  num_scenes:
    train: ${data.num_train}
    val: ${data.num_val}
    test: ${data.num_test}
  seed: 0
  hist_len: ${data.hist_len}
  fut_len: ${data.fut_len}
  dt: ${data.dt}
  use_maps: ${data.use_maps}
