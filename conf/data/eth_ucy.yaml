# ETH/UCY leave-one-out: data.fold=eth|hotel|univ|zara1|zara2 is the held-out test fold.
name: eth_ucy
root: ${oc.env:ADVDO_DATA_ROOT,datasets}
fold: eth
hist_len: 8
fut_len: 12
dt: 0.4
num_samples: 20
min_history: 8
use_maps: false
has_maps: false
batch_size: 32
eval_batch_size: 64
num_workers: 0
bucket_by_agents: false
train_rotation_deg: null  # training scenes turned by a random multiple of this (degrees); Trajectron++: 15
max_train_records: null
# every k-th record of each scene of the test split (1: all)
test_stride: 1
source:
  _target_: data.eth_ucy.EthUcySource
  root: ${data.root}
  fold: ${data.fold}
  hist_len: ${data.hist_len}
  fut_len: ${data.fut_len}
  dt: ${data.dt}
  min_history: ${data.min_history}
