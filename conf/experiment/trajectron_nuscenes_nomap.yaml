# @package _global_
# Trajectron++ on nuScenes without the map encoder.
defaults:
  - trajectron_nuscenes

model:
  use_map: false
tags: [trajectron, nuscenes, nomap]
