# nuScenes prediction labels + raster maps under ${data.root}/nuscenes_pred (see README).
name: nuscenes
root: ${oc.env:ADVDO_DATA_ROOT,datasets}
hist_len: 4
fut_len: 12
dt: 0.5
num_samples: 5
min_history: 2
use_maps: true
has_maps: ${data.use_maps}
# split folders under nuscenes_pred/label/; the shared copy has no test folder: use data.test_split=val
train_split: train
val_split: val
test_split: test
batch_size: 32
eval_batch_size: 32
num_workers: 0
bucket_by_agents: false
train_rotation_deg: null  # training scenes turned by a random multiple of this (degrees); Trajectron++: 15
max_train_records: null
# every k-th record of each scene of the test split (robust-training tables: 4, all 185 val scenes)
test_stride: 1
source:
  _target_: data.nuscenes.NuScenesSource
  root: ${data.root}
  hist_len: ${data.hist_len}
  fut_len: ${data.fut_len}
  dt: ${data.dt}
  min_history: ${data.min_history}
  use_maps: ${data.use_maps}
  splits:
    train: ${data.train_split}
    val: ${data.val_split}
    test: ${data.test_split}
