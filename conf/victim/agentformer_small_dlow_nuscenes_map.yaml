# @package _global_
# Robust fine-tuning of the released AgentFormer small + DLow (map; the model the paper attacks), started
# from pretrained/agentformer_small_dlow_nuscenes_map.ckpt and evaluated as the whole predictor (stage 1 +
# DLow). A victim composes with a Table C row (experiment=benign|rob_ours|...):
#   python train.py victim=agentformer_small_dlow_nuscenes_map experiment=rob_ours_fast seed=0
# What is trained: the DLow Q-net (model.finetune_predictor=false, the recipe's stage 2) or stage 1 and the
# Q-net jointly (true, the victim agentformer_small_dlow_nuscenes_map_joint); the pilot between the two is in
# docs/results.md. Every row trains the same
# optimizer steps (one pass over train:fit) and is validated on train:tune; val is never seen.
defaults:
  - override /data: nuscenes
  - override /model: agentformer_dlow

victim: agentformer_small_dlow_nuscenes_map
init_ckpt: ${paths.root_dir}/pretrained/agentformer_small_dlow_nuscenes_map.ckpt
data:
  train_split: train:fit
  val_split: train:tune
  test_split: val
  use_maps: true
  bucket_by_agents: true
model:
  diversity_weight: 0.1
  finetune_predictor: false  # the Q-net alone: the pilot's first arm, no robustness (docs/results.md)
  # the release's stage-1 architecture (its stored model_config; tests/test_robust_training_infra.py checks
  # that the two agree)
  predictor:
    fut_len: ${data.fut_len}
    num_samples: ${data.num_samples}
    use_map: true
    use_heading: true
    d_model: 64
    ff_dim: 128
    nhead: 4
    num_layers: 1
    dropout: 0.1
    z_dim: 32
    dec_mlp: [128, 64]
    map_dim: 32
    map_patch_px: 100
    traj_scale: 10.0
    kl_clip: 2.0
    rotate_scenes: true
    ar_detach: true
optim:
  lr: 2.5e-4  # fine-tuning: a quarter of the recipes' 1e-3
  scheduler: null
trainer:
  max_epochs: 1
  gradient_clip_val: 1.0
test: false
robustness:
  attacks: []
tags: [agentformer, dlow, nuscenes, map, robust_finetune]
