# Trajectron++ (Salzmann et al., ECCV 2020); see docs/trajectron.md.
# Optimiser settings of the original (wired in conf/train.yaml / experiments, not here): Adam, lr 3e-3
# nuScenes / 1e-3 ETH-UCY, per-iteration exponential decay 0.9999, gradient clip 1.0, batch 256.
_target_: models.trajectron.Trajectron
fut_len: ${data.fut_len}
num_samples: ${data.num_samples}
use_map: ${data.has_maps}
node_types: [VEHICLE, PEDESTRIAN]
attention_radius:  # metres, node type -> neighbour type (nuScenes values; ETH/UCY uses 3.0)
  VEHICLE: {VEHICLE: 30.0, PEDESTRIAN: 20.0}
  PEDESTRIAN: {VEHICLE: 20.0, PEDESTRIAN: 10.0}
map_lr: 8.0e-4  # the map encoder's own learning rate (param_groups)
log_likelihood_clip: 6.0
kl_floor: 0.07
kl_weight: 100.0
kl_crossover: 400.0  # KL weight is a sigmoid from 0 to kl_weight centred here (training iterations)
