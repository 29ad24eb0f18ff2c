# @package _global_
# Table C, "Rob-search": adversarial training on Zhang et al.'s search examples (dataset-statistics
# bounds of the training split). See experiment/benign.yaml for the commands.
defaults:
  - override /regime: adversarial
  - override /attack: search
label: Rob-search
tags: [table_c, rob_search]
