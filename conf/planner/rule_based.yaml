# Rule-based planner after STRIVE (planning/planners.py): the route's lane centre, IDM speed: free road
# towards the target speed (the ego's speed at the rollout's start), braking for the nearest predicted
# conflict in the lane corridor.
_target_: planning.planners.RuleBasedPlanner
horizon: ${data.fut_len}   # plan steps of data.dt (12 x 0.5 s = 6 s)
substeps: 5                # speed-law steps per dt
acc_max: 2.0               # m/s^2, IDM maximum acceleration
decel: 3.0                 # m/s^2, IDM comfortable deceleration
decel_max: 8.0             # m/s^2, the strongest braking applied
gap_min: 2.0               # m, IDM standstill gap
headway: 1.5               # s, IDM time headway
corridor_margin: 0.3       # m added to the half widths: which predicted boxes are in the lane
conflict_buffer: 3.0       # m: a predicted corridor entry this close to where the ego would be is yielded to
clear_time: 1.0            # s the ego keeps yielding after the agent is predicted out of the corridor
delta: 4.0                 # IDM free-road exponent: acc_max (1 - (v / v_target)^delta)
settle_time: 2.0           # s to return to the lane centre from the current lateral offset
