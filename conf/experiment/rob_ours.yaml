# @package _global_
# Table C, "Rob-ours": adversarial training on AdvDO Opt-init examples (the default run).
# See experiment/benign.yaml for the commands.
defaults:
  - override /regime: adversarial
  - override /attack: advdo_opt_init
label: Rob-ours
tags: [table_c, rob_ours]
