# AgentFormer stage 1 (Yuan et al., ICCV 2021), paper sizes; nuScenes w/ map = 6,323,331 parameters.
# ETH/UCY as in the original: model.use_heading=false (data.has_maps is false there). See docs/agentformer.md.
_target_: models.agentformer.AgentFormer
fut_len: ${data.fut_len}
num_samples: ${data.num_samples}
use_map: ${data.has_maps}
use_heading: true
d_model: 256
ff_dim: 512
nhead: 8
num_layers: 2
dropout: 0.1
z_dim: 32
dec_mlp: [512, 256]
map_dim: 32
map_patch_px: 100
traj_scale: 10.0
# scene origin: the mean of every agent's whole history (true) or of the current positions (false)
scene_orig_all_past: false
# free bits: the per-scene KL is clamped from below at this value
kl_clip: 2.0
# random rotation of each training scene about its origin
rotate_scenes: true
# feed back detached predictions in training (the original's ar_detach); eval keeps the full gradient
ar_detach: true
