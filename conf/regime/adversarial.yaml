# Adversarial training: each (attacked) training batch is replaced by the `attack` group's adversarial
# batch before the loss. attack=advdo_opt_init: Rob-ours; attack=search: Rob-search.
_target_: trainers.regimes.Adversarial
# PGD steps of the training attack (overrides attack.steps; null: the attack's own, 30)
attack_steps: 10
# which iterate trains the model: last (Madry-style PGD training: K forwards + K input-only backwards)
# or best (the evaluation setting: the input and every iterate scored, two extra forwards); null: the
# attack's own (attack.iterate)
attack_iterate: last
# loss = (1 - clean_weight) * loss(adversarial batch) + clean_weight * loss(clean batch)
clean_weight: 0.0
# share of training batches attacked (a seeded draw per batch, independent of the data order)
adv_fraction: 1.0
# --- beyond the paper (docs/robust_training.md, "Regimes beyond the paper"); all off by default ---
# hybrid schedule: the clean weight ramps linearly from clean_weight_start (null: constant) to
# clean_weight over schedule_epochs epochs
clean_weight_start: null
schedule_epochs: 0
# TRADES-style consistency: + weight * mean squared distance (m^2) between clean and adversarial
# predicted samples under the same latent draws and dropout masks
consistency_weight: 0.0
# directional augmentation (a regime/augment.yaml augmenter node) applied before the attack, per agent
# with probability aug_prob; null: none
augmenter: null
aug_prob: 0.5
# curriculum on attack strength, e.g. {steps: [2, 10], eps: [0.5, 1.0], epochs: 5}; null: none
curriculum: null
# the attack draws the same latent samples at every step (a deterministic path through the CVAE)
deterministic_attack: false
# conf/attack names run on every validation and test epoch (val_adv/<name>/..., test_adv/<name>/...),
# with val_attack_steps PGD steps, on the first val_batches batches (null: all)
val_attacks: [advdo_opt_init, search]
val_attack_steps: 5
val_batches: 8
# checkpoint selection (callbacks.model_checkpoint monitors val/selection_minADE_K): robust = (clean + the
# worst attacked val minADE_K) / 2 on the attacked batches, val/robust_minADE_K; clean = val/minADE_K
# (biased against robustness)
selection: robust
