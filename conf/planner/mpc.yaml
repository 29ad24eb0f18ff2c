# Conformal lattice + MPC (planning/planners.py): lateral offsets x speed profiles in the route frame,
# scored on the predictions and the raster; the best is tracked by a batched shooting MPC on the bicycle model.
_target_: planning.planners.LatticeMPCPlanner
horizon: ${data.fut_len}   # plan steps of data.dt (12 x 0.5 s = 6 s)
offsets: [-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]        # m, lateral targets (left positive)
accelerations: [-6.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0]  # m/s^2, constant-acceleration speed profiles (+ the IDM profile)
settle_time: 3.0           # s to reach the lateral target (smoothstep)
check_substeps: 2          # collision checks per dt (must divide substeps)
margin: 1.0                # m, clearance below which the collision cost grows
w_collision: 10.0
w_offroad: 4.0
w_progress: 2.0
w_comfort: 0.2
substeps: 4                # MPC control steps per dt (0.125 s)
iterations: 100            # projected Adam steps of the MPC
lr: 0.05
w_control: 0.01            # control effort and smoothness weight of the MPC
bounds: {}                 # overrides of advdo.bounds.PhysicalBounds (here acc_min -8, acc_max 2, speed_max 20)
