# Randomized smoothing (Schumann et al. 2026; models/defence.py, docs/defences.md): `copies` noisy copies of
# the observed history in ONE batched call of the predictor; output sample k = mean over the copies of their
# sample k. Evaluate it with expectation over its noise:
#   python eval.py ckpt_path=... defence=randomized_smoothing defence.sigma=0.1 \
#       'attacks=[none,opt_init,adaptive]'
_target_: models.defence.RandomizedSmoothing
sigma: 0.25         # metres: std of the noise on each observed position (noise=controls: of the current one)
copies: 20          # N noisy copies per call (theirs: 20); costs N x the predictor's batch
noise: positions    # positions | controls (dense bicycle-model controls: kinematically consistent copies)
agents: scored      # scored (pred_mask, theirs) | all (every real agent)
