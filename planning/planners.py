"""Planners that drive the ego on the predictions of the other agents (AdvDO appendix, Table 2).

Both read the same scene state as the predictors (`PlanningInput`): the ego's state and route, the other
agents' K predicted futures with their current positions and box sizes, and the drivable raster. Both
return the planned ego states [B, T + 1, 4] = (x, y, heading, speed) every dt (index 0: now), batched
over the B scenes with no Python loop over scenes.

- `RuleBasedPlanner` (after STRIVE, Rempe et al. 2022): follows the route's lane centre; its speed is IDM
  (Treiber et al. 2000): free road towards the target speed, braking for the nearest predicted conflict
  in its lane corridor.
  It cannot swerve, so it never leaves the lane, and it cannot dodge what comes at it from the side.
- `LatticeMPCPlanner` (conformal lattice after McNaughton et al. 2011, then MPC): samples lateral
  offsets x speed profiles in the route's Frenet frame, scores them (collision with the predicted agents'
  footprints, off-road on the raster, progress, comfort), and tracks the best with a batched
  shooting MPC on the kinematic bicycle model of `advdo.dynamics` (docs/planners.md: why not casadi).

Time steps: plans have T = `horizon` steps of dt (0.5 s on nuScenes); the rule-based speed law and the
MPC run on `substeps` finer steps, collisions are scored on `check_substeps` steps per dt.

What a planner knows: its state, the predictions, the raster, the route's geometry (the ego's logged path,
standing for the route a navigation system gives; `Route.progress`, the logged arc positions, is not
passed: `Route.geometry()`) and a target speed known at the rollout's start (`PlanningInput.target_speed`,
the ego's speed there). Nothing else of the logged future reaches a planner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from advdo.bounds import PhysicalBounds
from advdo.dynamics import inverse, rollout
from data.batch import RasterMap
from planning.geometry import box_corners, clearance, interpolate_steps, path_headings
from planning.route import Route

CURVATURE_SCALE = 0.05  # 1/m per unit of the MPC's scaled curvature


@dataclass(frozen=True)
class PlanningInput:
    """What a planner sees at one planning time."""

    state: Tensor  # [B, 4] ego (x, y, heading, speed), scene frame
    frame: int  # index of the planning time in the world's frames (for bookkeeping; no logged future)
    samples: Tensor  # [B, N, K, T, 2] predicted futures of the agents
    agents: Tensor  # [B, N] bool: predictions to respect (real agents other than the ego)
    current: Tensor  # [B, N, 2] the agents' current positions (where their predictions start)
    current_heading: Tensor  # [B, N]
    sizes: Tensor  # [B, N, 2] (length, width) of the agents' boxes
    ego_size: Tensor  # [B, 2]
    route: Route
    maps: RasterMap | None
    dt: float
    target_speed: Tensor | None = None  # [B] m/s, the free-road speed (None: the current speed)

    def target(self) -> Tensor:
        """[B] the free-road target speed (the current speed where none is given)."""
        return self.state[:, 3] if self.target_speed is None else self.target_speed


def _smoothstep(x: Tensor) -> Tensor:
    x = x.clamp(0, 1)
    return x * x * (3 - 2 * x)


def predicted_paths(inp: PlanningInput, substeps: int) -> tuple[Tensor, Tensor]:
    """Predicted positions [B, N, K, T*substeps + 1, 2] (index 0: now) and headings, linear in time."""
    b, n, k, t, _ = inp.samples.shape
    start = inp.current[:, :, None, None].expand(b, n, k, 1, 2)
    path = torch.cat([start, inp.samples], 3)  # [B, N, K, T+1, 2]
    heading = path_headings(path, inp.current_heading[:, :, None].expand(b, n, k))
    if substeps > 1:
        path = interpolate_steps(path, substeps, dim=3)
        heading = torch.cat([heading[..., :-1].repeat_interleave(substeps, -1), heading[..., -1:]], -1)
    return path, heading


def free_road_law(v: Tensor, target: Tensor, acc_max: float, delta: float) -> Tensor:
    """IDM's free-road acceleration [B] acc_max (1 - (v / v0)^delta) towards the target speed v0 [B]
    (v0 floored at 0.1 m/s: a stopped ego's target keeps it, almost, where it is)."""
    return acc_max * (1 - (v / target.clamp(min=0.1)) ** delta)


class RuleBasedPlanner:
    """Lane-centre following with an IDM speed law that brakes for predicted conflicts (module docstring).

    IDM (Treiber et al. 2000) interaction term a = acc_max (1 - (s* / gap)^2), s* = gap_min + v headway
    + v dv / (2 sqrt(acc_max decel)) towards the nearest obstacle ahead, over every agent and every one of
    the K samples (the most cautious). Obstacles:
    - car following: a predicted box whose lateral offset overlaps the ego's lane corridor at the same
      time, with its predicted speed along the route;
    - yielding: an agent not in the corridor now but predicted to enter it where the ego, going on at its
      current speed, would be at about that time (within the half lengths + `conflict_buffer` metres): a
      standing obstacle at the first arc position where it is predicted inside the corridor, until it is
      predicted to have left it (+ `clear_time`).
    The free-road term is IDM's, towards the target speed (`PlanningInput.target`); the smaller of the
    two is applied, within [-decel_max, acc_max].
    """

    def __init__(
        self,
        horizon: int = 12,
        substeps: int = 5,
        acc_max: float = 2.0,
        decel: float = 3.0,
        decel_max: float = 8.0,
        gap_min: float = 2.0,
        headway: float = 1.5,
        corridor_margin: float = 0.3,
        conflict_buffer: float = 3.0,
        clear_time: float = 1.0,
        delta: float = 4.0,
        settle_time: float = 2.0,
    ) -> None:
        if horizon < 1 or substeps < 1:
            raise ValueError(f"planner.horizon and planner.substeps must be >= 1, got {horizon}, {substeps}")
        if min(acc_max, decel, decel_max, headway, settle_time) <= 0:
            raise ValueError("planner.acc_max, decel, decel_max, headway and settle_time must be positive")
        self.horizon, self.substeps = horizon, substeps
        self.acc_max, self.decel, self.decel_max = acc_max, decel, decel_max
        self.gap_min, self.headway, self.corridor_margin = gap_min, headway, corridor_margin
        self.conflict_buffer, self.clear_time = conflict_buffer, clear_time
        self.delta, self.settle_time = delta, settle_time

    def __call__(self, inp: PlanningInput) -> Tensor:
        f = self.substeps
        s_all, v_all, d_all = self.speed_profile(inp)
        s_t, v_t, d_t = s_all[:, ::f], v_all[:, ::f], d_all[:, ::f]  # [B, T+1]
        xy, _ = inp.route.at(s_t, d_t)
        xy = torch.cat([inp.state[:, None, :2], xy[:, 1:]], 1)
        heading = path_headings(xy, inp.state[:, 2])
        return torch.cat([xy, heading[..., None], v_t[..., None]], -1)

    def speed_profile(self, inp: PlanningInput) -> tuple[Tensor, Tensor, Tensor]:
        """Arc positions s, speeds v and lateral offsets d [B, T substeps + 1] of the plan, every
        dt / substeps (the lattice planner's IDM candidate too)."""
        route, f = inp.route, self.substeps
        h = inp.dt / f
        steps = self.horizon * f
        s0, d0 = route.project(inp.state[:, None, :2])  # [B, 1]
        # predicted boxes in the route frame, at the 0.5 s steps (projecting is the costly part)
        b, n, k = inp.samples.shape[:3]
        path = torch.cat([inp.current[:, :, None, None].expand(b, n, k, 1, 2), inp.samples], 3)
        so, do = route.project(path[..., : self.horizon + 1, :])  # [B, N, K, T+1]
        t_sub = torch.arange(steps + 1, device=so.device, dtype=so.dtype) / f
        i0 = t_sub.floor().clamp(max=self.horizon - 1).long()
        w = t_sub - i0
        so_d = so[..., i0] + w * (so[..., i0 + 1] - so[..., i0])  # [B, N, K, steps+1]
        do_d = do[..., i0] + w * (do[..., i0 + 1] - do[..., i0])
        vo = (so[..., 1:] - so[..., :-1]) / inp.dt  # along-route speed [B, N, K, T]
        half_len = ((inp.ego_size[:, None, 0] + inp.sizes[..., 0]) / 2)[:, :, None]  # [B, N, 1]
        half_wid = ((inp.ego_size[:, None, 1] + inp.sizes[..., 1]) / 2 + self.corridor_margin)[:, :, None]
        d_ego = d0 * (1 - _smoothstep(t_sub / self.settle_time))  # [B, steps+1]
        agents = inp.agents[:, :, None]
        s, v = s0[:, 0], inp.state[:, 3]
        # yielding: predicted corridor entries where the ego, at its current speed, would be then
        t_plan = torch.arange(self.horizon + 1, device=so.device, dtype=so.dtype) * inp.dt
        inside_t = ((do - d_ego[:, None, None, ::f]).abs() < half_wid[..., None]) & agents[..., None]
        s_go = s[:, None, None, None] + v[:, None, None, None] * t_plan  # [B, 1, 1, T+1]
        near = (so - s_go).abs() < half_len[..., None] + self.conflict_buffer
        ahead_t = so > s[:, None, None, None]
        yields = (inside_t & near & ahead_t).any(-1) & ~inside_t[..., 0]  # [B, N, K]
        entry = torch.where(inside_t & ahead_t, so, torch.inf).amin(-1)
        last = torch.where(inside_t, t_plan, -torch.inf).amax(-1) + self.clear_time
        entry = torch.where(yields, entry, torch.inf).flatten(1)  # [B, N K]
        last = last.flatten(1)
        ss, vs = [s], [v]
        target = inp.target()
        sqrt_ab = 2 * (self.acc_max * self.decel) ** 0.5
        for j in range(steps):
            ahead = (so_d[..., j] > s[:, None, None]) & agents
            inside = (do_d[..., j] - d_ego[:, j, None, None]).abs() < half_wid
            gap = torch.where(ahead & inside, so_d[..., j] - s[:, None, None] - half_len, torch.inf)
            standing = torch.where(
                t_sub[j] <= last, entry - s[:, None] - half_len.expand(-1, -1, k).flatten(1), torch.inf
            )
            gap = torch.cat([gap.flatten(1), standing], 1)  # [B, 2 N K]
            lead = gap.argmin(1)
            g = gap.gather(1, lead[:, None])[:, 0]
            v_obs = torch.cat(
                [vo[..., min(j // f, self.horizon - 1)].flatten(1), torch.zeros_like(standing)], 1
            )
            v_lead = v_obs.gather(1, lead[:, None])[:, 0]
            star = self.gap_min + (v * self.headway + v * (v - v_lead) / sqrt_ab).clamp(min=0)
            a_idm = self.acc_max * (1 - (star / g.clamp(min=0.1)) ** 2)
            a_free = free_road_law(v, target, self.acc_max, self.delta)
            a = torch.where(torch.isfinite(g), torch.minimum(a_free, a_idm), a_free)
            a = a.clamp(-self.decel_max, self.acc_max)
            s = s + v * h
            v = (v + a * h).clamp(min=0)
            ss.append(s)
            vs.append(v)
        return torch.stack(ss, 1), torch.stack(vs, 1), d_ego


class LatticeMPCPlanner:
    """Conformal lattice in the route frame scored on the predictions, tracked by MPC (module docstring).

    Candidates: every lateral target offset (reached with a smoothstep over `settle_time`) x every speed
    profile (each constant acceleration of `accelerations`, clipped at speed 0, plus the rule-based
    planner's IDM profile: free road towards the target speed, car following and yielding on the
    predictions). Cost per candidate (weights `w_*`):
    - collision: mean over the K samples of max over agents and time of relu(1 - clearance / margin),
      clearance between the disc covers of the ego's and the agents' boxes (`planning.geometry`);
    - off-road: share of time steps where a corner or the centre of the ego's box is off the raster;
    - progress: shortfall (and, at half the weight, overshoot) of the final arc position along the route
      against driving on at the target speed, relative to that distance;
    - comfort: mean squared longitudinal and lateral acceleration (/ 4 m^2/s^4), plus |offset| / 3.5 m.
    MPC: the best candidate's positions are tracked by the controls (acceleration, curvature) of the
    bicycle model at dt / substeps, started from the inverse model of the candidate and improved by
    `iterations` projected Adam steps on all scenes at once (Adam is elementwise, so every scene's
    problem is solved independently); the controls stay within `bounds` (speed >= 0).
    """

    def __init__(
        self,
        horizon: int = 12,
        offsets: Sequence[float] = (-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0),
        accelerations: Sequence[float] = (-6.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0),
        settle_time: float = 3.0,
        check_substeps: int = 2,
        margin: float = 1.0,
        w_collision: float = 10.0,
        w_offroad: float = 4.0,
        w_progress: float = 2.0,
        w_comfort: float = 0.2,
        substeps: int = 4,
        iterations: int = 100,
        lr: float = 0.05,
        w_control: float = 0.01,
        bounds: dict | None = None,
    ) -> None:
        if not offsets or not accelerations:
            raise ValueError("planner.offsets and planner.accelerations must be non-empty")
        if min(horizon, check_substeps, substeps) < 1 or iterations < 0:
            raise ValueError(
                f"planner.horizon, check_substeps, substeps must be >= 1 and planner.iterations >= 0, got "
                f"{horizon}, {check_substeps}, {substeps}, {iterations}"
            )
        if substeps % check_substeps:
            raise ValueError(
                f"planner.check_substeps={check_substeps} must divide planner.substeps={substeps}"
            )
        if margin <= 0 or settle_time <= 0:
            raise ValueError(
                f"planner.margin and planner.settle_time must be positive, got {margin}, {settle_time}"
            )
        self.horizon = horizon
        self.offsets, self.accelerations = tuple(offsets), tuple(accelerations)
        self.settle_time, self.check_substeps, self.margin = settle_time, check_substeps, margin
        self.w_collision, self.w_offroad = w_collision, w_offroad
        self.w_progress, self.w_comfort = w_progress, w_comfort
        self.substeps, self.iterations, self.lr, self.w_control = substeps, iterations, lr, w_control
        self.bounds = PhysicalBounds(**{"acc_min": -8.0, "acc_max": 2.0, "speed_max": 20.0, **(bounds or {})})
        # the IDM candidate: the rule-based planner's speed law on the MPC's steps, within its bounds
        self.follower = RuleBasedPlanner(
            horizon, substeps, acc_max=self.bounds.acc_max, decel_max=-self.bounds.acc_min
        )

    def candidates(self, inp: PlanningInput) -> tuple[Tensor, Tensor, Tensor]:
        """Frenet candidates s, d and speeds v [B, C, T f + 1] every dt / substeps (f = substeps),
        C = offsets x (accelerations + 1)."""
        f = self.substeps
        h = inp.dt / f
        steps = self.horizon * f
        s0, d0 = inp.route.project(inp.state[:, None, :2])  # [B, 1]
        v0 = inp.state[:, 3:4]
        acc = inp.state.new_tensor(self.accelerations)  # [P]
        # constant accelerations, clipped at standstill: speeds then arc positions (trapezoids)
        time = torch.arange(steps + 1, device=acc.device, dtype=acc.dtype) * h
        top = v0.clamp(min=self.bounds.speed_max)[:, None]  # a faster ego may keep, not gain, speed
        v = torch.minimum((v0[:, None] + acc[None, :, None] * time).clamp(min=0), top)  # [B, P, Tf+1]
        s = s0[:, None] + torch.cat(
            [torch.zeros_like(v[..., :1]), torch.cumsum((v[..., 1:] + v[..., :-1]) / 2 * h, -1)], -1
        )
        # the IDM profile (the rule-based planner's speed law: target speed, car following, yielding)
        sl, vl, _ = self.follower.speed_profile(inp)
        s = torch.cat([s, sl[:, None]], 1)  # [B, P+1, Tf+1]
        v = torch.cat([v, vl[:, None]], 1)
        target = inp.state.new_tensor(self.offsets)  # [O]
        d = d0[:, None] + (target[None, :, None] - d0[:, None]) * _smoothstep(time / self.settle_time)
        b, p, o = s.shape[0], s.shape[1], d.shape[1]
        s_c = s[:, None].expand(-1, o, -1, -1).reshape(b, o * p, steps + 1)
        v_c = v[:, None].expand(-1, o, -1, -1).reshape(b, o * p, steps + 1)
        d_c = d[:, :, None].expand(-1, -1, p, -1).reshape(b, o * p, steps + 1)
        return s_c, d_c, v_c

    def costs(self, inp: PlanningInput, xy: Tensor, heading: Tensor, s: Tensor, d: Tensor, v: Tensor) -> dict:
        """Cost terms [B, C] of candidates with positions xy [B, C, T f + 1, 2], headings, Frenet s, d and
        speeds [B, C, T f + 1] (module docstring); collisions on check_substeps steps per dt."""
        every = self.substeps // self.check_substeps
        h = inp.dt / self.substeps
        xy_c, head_c = xy[:, :, ::every], heading[:, :, ::every]  # [B, C, T c + 1, ...]
        others, others_h = predicted_paths(inp, self.check_substeps)  # [B, N, K, T c + 1, 2]
        gap = clearance(
            xy_c[:, :, None, None, 1:],
            head_c[:, :, None, None, 1:],
            inp.ego_size[:, None, None, None, None],
            others[:, None, ..., 1:, :],
            others_h[:, None, ..., 1:],
            inp.sizes[:, None, :, None, None],
        )  # [B, C, N, K, T c]: not now, the ego cannot change that
        pen = torch.relu(1 - gap / self.margin)
        pen = torch.where(inp.agents[:, None, :, None, None], pen, torch.zeros_like(pen))
        collision = pen.amax(-1).amax(2).mean(-1)  # max over time and agents, mean over samples
        if inp.maps is not None:
            every_dt = slice(self.substeps, None, self.substeps)
            step = xy[:, :, every_dt]
            corners = box_corners(step, heading[:, :, every_dt], inp.ego_size[:, None, None])
            off = ~inp.maps.is_drivable(torch.cat([step[:, :, :, None], corners], 3))  # [B, C, T, 5]
            offroad = off.any(-1).to(xy.dtype).mean(-1)
        else:
            offroad = torch.zeros_like(collision)
        # progress along the route against driving on at the target speed (nothing of the log's speed)
        ref = s[:, :1, 0] + inp.target()[:, None] * (self.horizon * inp.dt)  # [B, 1]
        scale = (ref - s[:, :1, 0]).clamp(min=5.0)
        final = s[..., -1]
        progress = (torch.relu(ref - final) + 0.5 * torch.relu(final - ref - 2.0)) / scale
        a_long = torch.diff(v, dim=-1) / h
        a_lat = torch.diff(d, n=2, dim=-1) / h**2
        comfort = (a_long**2).mean(-1) / 4 + (a_lat**2).mean(-1) / 4 + d[..., -1].abs() / 3.5
        return {"collision": collision, "offroad": offroad, "progress": progress, "comfort": comfort}

    def select(self, inp: PlanningInput) -> Tensor:
        """The best candidate's positions [B, T f + 1, 2] every dt / substeps."""
        s, d, v = self.candidates(inp)
        xy, _ = inp.route.at(s, d)
        xy = torch.cat([inp.state[:, None, None, :2].expand(-1, xy.shape[1], 1, 2), xy[:, :, 1:]], 2)
        heading = path_headings(xy, inp.state[:, None, 2].expand(-1, xy.shape[1]))
        c = self.costs(inp, xy, heading, s, d, v)
        total = (
            self.w_collision * c["collision"]
            + self.w_offroad * c["offroad"]
            + self.w_progress * c["progress"]
            + self.w_comfort * c["comfort"]
        )
        best = total.argmin(1)
        return xy[torch.arange(len(best), device=best.device), best]

    def initial_controls(self, state: Tensor, ref: Tensor, h: float) -> Tensor:
        """The MPC's start [B, L, 2]: the inverse model of the reference [B, L+1, 2], made feasible."""
        _, u0 = inverse(ref, h, heading_fallback=state[:, 2])
        return self.bounds.project_controls(u0, state[:, 3], h, backward=False)

    def tracking_cost(self, state: Tensor, z: Tensor, ref: Tensor, h: float) -> Tensor:
        """The MPC objective [B] of scaled controls z [B, L, 2] = (acceleration, curvature /
        CURVATURE_SCALE): mean squared position error of their bicycle rollout from state [B, 4] against
        ref [B, L+1, 2], plus w_control x (effort + 10 x change) of z."""
        states = rollout(state, z * z.new_tensor([1.0, CURVATURE_SCALE]), h)
        err = ((states[:, 1:, :2] - ref[:, 1:]) ** 2).sum(-1).mean(-1)
        effort = (z**2).sum(-1).mean(-1) + (torch.diff(z, dim=1) ** 2).sum(-1).mean(-1) * 10
        return err + self.w_control * effort

    def solve(self, state: Tensor, ref: Tensor, h: float) -> Tensor:
        """Controls [B, L, 2] that minimise `tracking_cost` within the bounds: projected Adam on the
        scaled controls, all scenes at once (Adam is elementwise: every scene's problem is its own)."""
        scale = ref.new_tensor([1.0, CURVATURE_SCALE])  # Adam steps of ~lr m/s^2 and ~lr / 20 1/m
        v0 = state[:, 3]
        with torch.enable_grad():
            z = (self.initial_controls(state, ref, h) / scale).detach().requires_grad_(True)
            opt = torch.optim.Adam([z], lr=self.lr)
            for _ in range(self.iterations):
                loss = self.tracking_cost(state, z, ref, h).sum()
                opt.zero_grad()
                loss.backward()
                opt.step()
                with torch.no_grad():
                    z.copy_(self.bounds.project_controls(z * scale, v0, h, backward=False) / scale)
        return z.detach() * scale

    def track(self, state: Tensor, ref: Tensor, dt: float) -> Tensor:
        """MPC: bicycle states [B, T+1, 4] every dt from `state` [B, 4] that track positions ref
        [B, T f + 1, 2] given every dt / substeps."""
        f = self.substeps
        h = dt / f
        with torch.no_grad():
            states = rollout(state, self.solve(state, ref, h), h)
        return states[:, ::f]

    def __call__(self, inp: PlanningInput) -> Tensor:
        with torch.no_grad():
            ref = self.select(inp)
        return self.track(inp.state, ref, inp.dt)
