# AdvDO Opt-init (paper §4): the oldest dense state is fixed, the current position moves.
_target_: advdo.attacks.AdvDO
mode: opt_init
steps: 30            # PGD steps (paper: 30)
acc_step: 0.1        # m/s^2 per sign step
curvature_step: 0.01 # 1/m per sign step
alpha: 0.3           # l_col weight
beta: 0.1            # l_bh weight
gamma: 1.0           # l_dyn weight (not given in the paper)
eps: 1.0             # l_bh tolerance, m (half a lane)
target: all          # adv (Motion) | others (Interaction) | all
kind: ade            # ade | fde (best of K)
agent: closest       # closest | first | random | each
min_speed: 1.0       # m/s, eligible adversarial agents
num_frames: 1        # L_p consecutive predictions (see advdo_sequential)
num_samples: ${data.num_samples}
factor: 5            # dense upsampling (0.5 s -> 0.1 s)
recon_steps: 5       # Adam steps of the reconstruction (paper: 5)
recon_lr: 0.02
bounds:
  acc_min: -4.0
  acc_max: 2.0
  curvature_max: 0.2
  speed_max: 15.0
  curvature_rate_max: 0.05
  lateral_acc_max: 3.0
iterate: best        # best: lowest attack loss over the input and every iterate | last: final iterate
seed: 0
