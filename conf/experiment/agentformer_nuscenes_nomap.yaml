# @package _global_
# AgentFormer (small CPU preset) on nuScenes without the map branch.
defaults:
  - agentformer_nuscenes

model:
  use_map: false
tags: [agentformer, nuscenes, nomap]
