# Lightning DDP: one process per device (gloo on CPU, nccl on GPUs). Data shards come from Lightning's
# DistributedSampler; metrics are torchmetrics (synced); rank 0 writes metrics.json and the tables.
#   CPU:   python train.py trainer=ddp trainer.devices=2
#   GPUs:  python train.py trainer=ddp trainer.accelerator=gpu trainer.devices=4
# A multirun (-m) needs trainer.strategy=ddp_spawn locally (the ddp launcher re-runs the command line),
# or the submitit SLURM launcher (docs/robust_training.md).
defaults:
  - default
strategy: ddp
devices: 2
num_nodes: 1
sync_batchnorm: false
