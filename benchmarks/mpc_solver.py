"""The lattice + MPC planner's tracking problem: our batched torch solver against casadi + IPOPT.

python -m benchmarks.mpc_solver [planning overrides: ckpt_path=... data=nuscenes data.test_split=val] \\
    [--scenes 32] [--iterations 100 300]          (needs `pip install -e ".[mpc]"`: casadi)

On the first `--scenes` scenarios of `benchmarks.planning`'s selection, at the open-loop planning time:
the lattice's best candidate (`LatticeMPCPlanner.select`) is tracked (1) by `LatticeMPCPlanner.solve`
(projected Adam, all scenes in one batch) for each `--iterations`, and (2) by IPOPT through casadi's Opti
(single shooting of the same explicit-Euler bicycle model, the same objective and bounds, warm-started
from the same inverse-model controls, one scene at a time, the problem built once). Prints JSON: wall
time per solver for the batch, the objective (`LatticeMPCPlanner.tracking_cost` of the returned controls)
and the max position error over the horizon per scene (median, mean, max), and the ratio of each torch
objective to IPOPT's per scene. docs/planners.md quotes it.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import open_dict

from advdo.dynamics import rollout
from advdo.scenes import NoAttack
from benchmarks.planning import planner_configs, select_scenes
from data.datamodule import datamodule_from_config
from eval import CONF, build_predictor
from models.checkpoint import exit_on_checkpoint_error
from planning.ego import select_ego
from planning.planners import CURVATURE_SCALE, LatticeMPCPlanner, PlanningInput
from planning.rollout import World


def ipopt_solve(
    planner: LatticeMPCPlanner, state: torch.Tensor, ref: torch.Tensor, init: torch.Tensor, h: float
):
    """Controls [B, L, 2] from IPOPT, one scene at a time; and the number of failed solves."""
    import casadi as ca

    steps = ref.shape[1] - 1
    opti = ca.Opti()
    u = opti.variable(steps, 2)
    x0, target, v_max = opti.parameter(4), opti.parameter(steps + 1, 2), opti.parameter()
    x, y, theta, v = x0[0], x0[1], x0[2], x0[3]
    err, speeds = 0, []
    for t in range(steps):  # explicit Euler, as advdo.dynamics.rollout
        x, y = x + v * ca.cos(theta) * h, y + v * ca.sin(theta) * h
        theta, v = theta + v * u[t, 1] * h, v + u[t, 0] * h
        err += (x - target[t + 1, 0]) ** 2 + (y - target[t + 1, 1]) ** 2
        speeds.append(v)
    z = ca.horzcat(u[:, 0], u[:, 1] / CURVATURE_SCALE)
    effort = ca.sumsqr(z) / steps + 10 * ca.sumsqr(z[1:, :] - z[:-1, :]) / steps
    opti.minimize(err / steps + planner.w_control * effort)
    b = planner.bounds
    opti.subject_to(opti.bounded(b.acc_min, u[:, 0], b.acc_max))
    opti.subject_to(opti.bounded(-b.curvature_max, u[:, 1], b.curvature_max))
    speed = ca.vertcat(*speeds)
    opti.subject_to(speed >= 0)
    opti.subject_to(speed <= v_max)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    out, failed = [], 0
    for i in range(len(state)):
        opti.set_value(x0, state[i].double().numpy())
        opti.set_value(target, ref[i].double().numpy())
        opti.set_value(v_max, max(b.speed_max, float(state[i, 3])))
        opti.set_initial(u, init[i].double().numpy())
        try:
            value = opti.solve().value(u)
        except RuntimeError:
            failed += 1
            value = opti.debug.value(u)
        out.append(torch.as_tensor(value, dtype=state.dtype).reshape(steps, 2))
    return torch.stack(out), failed


def summary(planner: LatticeMPCPlanner, state, ref, controls, h: float, seconds: float) -> dict:
    with torch.no_grad():
        cost = planner.tracking_cost(state, controls / controls.new_tensor([1.0, CURVATURE_SCALE]), ref, h)
        err = (rollout(state, controls, h)[..., :2] - ref).norm(dim=-1).amax(-1)
    stats = {"seconds": round(seconds, 3)}
    for name, x in (("objective", cost), ("max_position_error_m", err)):
        stats[name] = {"median": float(x.median()), "mean": float(x.mean()), "max": float(x.max())}
    return stats, cost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--iterations", type=int, nargs="+", default=[100, 300])
    parser.add_argument("overrides", nargs="*", help="benchmarks.planning config overrides")
    args = parser.parse_args()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="planning", overrides=[*args.overrides, "planners=[mpc]"])
    torch.manual_seed(cfg.seed)
    (node,) = planner_configs(cfg).values()
    planner = instantiate(node)
    with exit_on_checkpoint_error():
        predictor = build_predictor(cfg).eval()
    h, lp = int(cfg.data.hist_len), int(cfg.num_frames)
    with open_dict(cfg):
        cfg.data.hist_len = h + lp - 1
    dataset = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=cfg.seed).dataset(cfg.eval.split)
    picked, _ = select_scenes(
        dataset, args.scenes, h, int(cfg.data.eval_batch_size), int(cfg.scene_separation)
    )
    batch = dataset.collate(picked)
    adv = NoAttack()(None, batch).adv_index
    ego = select_ego(batch, adv)
    world = World.from_batch(batch, ego, adv, h)
    start = h + lp - 2
    rows = torch.arange(batch.batch_size)
    window = world.window(start, world.track[rows, ego], world.heading[rows, ego])
    with torch.no_grad():
        samples = predictor(window, num_samples=int(cfg.data.num_samples)).samples
        inp = PlanningInput(
            state=world.ego_start(start),
            frame=start,
            samples=samples,
            agents=window.agent_mask & (torch.arange(window.num_agents)[None] != ego[:, None]),
            current=window.current,
            current_heading=window.heading[:, :, -1],
            sizes=world.sizes,
            ego_size=world.sizes[rows, ego],
            route=world.route,
            maps=batch.maps,
            dt=batch.dt,
        )
        ref = planner.select(inp)
    step = batch.dt / planner.substeps
    result: dict = {"scenes": batch.batch_size, "control_steps": ref.shape[1] - 1}
    costs = {}
    for iterations in args.iterations:
        planner.iterations = iterations
        t0 = time.perf_counter()
        controls = planner.solve(inp.state, ref, step)
        result[f"torch_adam_{iterations}"], costs[iterations] = summary(
            planner, inp.state, ref, controls, step, time.perf_counter() - t0
        )
    t0 = time.perf_counter()
    controls, failed = ipopt_solve(
        planner, inp.state, ref, planner.initial_controls(inp.state, ref, step), step
    )
    result["casadi_ipopt"], ipopt_cost = summary(
        planner, inp.state, ref, controls, step, time.perf_counter() - t0
    )
    result["casadi_ipopt"]["failed_solves"] = failed
    for iterations, cost in costs.items():
        result[f"torch_adam_{iterations}"]["objective_over_ipopt_median"] = float(
            (cost / ipopt_cost.clamp(min=1e-9)).median()
        )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
