# @package _global_
# AgentFormer stage 2 (DLow) on nuScenes without the map: the paper's no-map AgentFormer victim. The same
# recipe as agentformer_dlow_nuscenes; the map branch follows the stage-1 checkpoint, which must come from
# experiment=agentformer_nuscenes_nomap (its stored model config has use_map: false):
#   python train.py experiment=agentformer_dlow_nuscenes_nomap model.predictor_ckpt=<stage-1 run>/checkpoints/<best>.ckpt
defaults:
  - agentformer_dlow_nuscenes

tags: [agentformer, dlow, nuscenes, nomap]
