# Benign row: no perturbation; picks the adversarial agent like the attacks (Motion / Interaction split).
_target_: advdo.attacks.NoAttack
agent: closest
min_speed: 1.0
seed: 0
