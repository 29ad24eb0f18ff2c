# Plain training on the data (the Benign rows of Table C). Validation / test still run the attacks below.
_target_: trainers.regimes.Benign
# conf/attack names run on every validation and test epoch (val_adv/<name>/..., test_adv/<name>/...)
val_attacks: [advdo_opt_init, search]
# PGD steps of those attacks (cheaper than the paper's 30; null: the attack's own steps)
val_attack_steps: 5
# attack only the first n validation / test batches (null: all; 8 covers the generator's val and test)
val_batches: 8
