# AgentFormer with CPU-sized stacks (same architecture; map CNN unchanged). 296,963 parameters w/ map.
defaults:
  - agentformer
  - _self_
d_model: 64
ff_dim: 128
nhead: 4
num_layers: 1
dec_mlp: [128, 64]
