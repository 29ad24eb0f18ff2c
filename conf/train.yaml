# @package _global_
# python train.py [group=option ...] [key=value ...]; see README.md for every group and option.
defaults:
  - _self_
  - data: synthetic
  - model: lstm
  - optim: adam
  # training regime: adversarial (the default run: Rob-ours) | benign | augment; docs/robust_training.md
  - regime: adversarial
  # the training attack of regime=adversarial: advdo_opt_init (Rob-ours) | search (Rob-search)
  - attack: advdo_opt_init
  - trainer: default
  - callbacks: default
  - logger: tensorboard
  - paths: default
  # a released predictor to fine-tune (model + data + optimiser + init_ckpt), composed with a Table C
  # experiment row: victim=trajectron_nuscenes_map experiment=rob_ours (conf/victim/)
  - victim: null
  - experiment: null
  - hparams_search: null
  - debug: null

task_name: train
tags: []
# row name of this run in tables (benchmarks/table_c.py); the experiments set it
label: null
# name of the conf/victim option this run fine-tunes (the victims set it)
victim: null
seed: 0
# fit on the train split (false: only test, e.g. a parameter-free model or a given ckpt_path)
train: true
# test on the test split after fitting (with the best checkpoint when one exists)
test: true
# resume a run (train=true) or evaluate a checkpoint (train=false): <run dir>/checkpoints/last.ckpt
ckpt_path: null
# fine-tune: start from this checkpoint's predictor weights (fresh optimiser, schedule and epochs)
init_ckpt: null
# the value train.py returns, for sweeps (a key of metrics.json): by default the checkpoint selection
# criterion, taken at the selected checkpoint (train.py validates it again after fitting)
optimized_metric: val/selection_minADE_${data.num_samples}
# after testing: the test split under these conf/attack attacks (robustness.md / .json in the run dir,
# table printed); robustness.attacks=[] skips it. steps: PGD steps (null: each attack's own, 30)
robustness:
  attacks: [none, search, advdo_opt_init]
  steps: null
  max_batches: null

hydra:
  run:
    dir: outputs/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
