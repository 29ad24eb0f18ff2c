"""Open- and closed-loop rollouts of a planner on a predictor, and the events they are scored on.

A `World` holds B scenes over the frames of their tracks (a long-history SceneBatch: H + L_p - 1
history steps, then T future steps): every agent is replayed from its track, except the ego, which the
planner drives. An attacked world replaces the adversarial agent's history rows with the attack's, so
the adversary physically drives its adversarial history (and its recorded future afterwards: the
attack changes what the predictor sees of the past, not where the agent will be).

- Open loop (`replan=False`): one prediction at the start frame, one T-step plan, executed.
- Closed loop (`replan=True`): a prediction and a new plan every step (0.5 s on nuScenes) on the newest
  H-step history, in which the ego appears where it has really driven; one step of each plan executed.

Events (`events`): a collision is an overlap of the ego's box with the box of a replayed agent at any
time of the rollout (boxes interpolated linearly to dt / `substeps`; only steps where the agent is
observed; agents that overlap the ego's logged box at the start are annotation overlaps and skipped);
off-road is the ego's centre off the drivable raster at a step; hard braking is a deceleration below
-4 m/s^2 between two steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from data.batch import SceneBatch
from planning.geometry import CAR_SIZE, boxes_overlap, interpolate_steps, path_headings
from planning.planners import PlanningInput
from planning.route import Route, build_route

HARD_BRAKE = -4.0  # m/s^2

Planner = Callable[[PlanningInput], Tensor]


@dataclass(frozen=True)
class World:
    """B scenes over F = H_long + T frames; the ego (`ego` [B]) is replaced by the planner."""

    batch: SceneBatch  # the long-history batch (agents, masks, maps, names)
    track: Tensor  # [B, N, F, 2]
    mask: Tensor  # [B, N, F] bool, observed
    heading: Tensor  # [B, N, F] annotated in the history, from the motion in the future
    sizes: Tensor  # [B, N, 2] (length, width)
    ego: Tensor  # [B] long
    adv: Tensor  # [B] long, -1: none
    route: Route
    hist_len: int  # H, the predictor's history

    @classmethod
    def from_batch(
        cls, batch: SceneBatch, ego: Tensor, adv: Tensor, hist_len: int, sizes: Tensor | None = None
    ) -> World:
        if bool((ego < 0).any()):
            raise ValueError("every scene of a World needs an ego (planning.ego.select_ego gave -1)")
        track = torch.cat([batch.hist, batch.fut], 2)
        mask = torch.cat([batch.hist_mask, batch.fut_mask], 2)
        future = path_headings(torch.cat([batch.hist[:, :, -1:], batch.fut], 2), batch.heading[:, :, -1])
        heading = torch.cat([batch.heading, future[..., 1:]], 2)
        if sizes is None:
            sizes = batch.hist.new_tensor(CAR_SIZE).expand(*batch.agent_mask.shape, 2)
        rows = torch.arange(batch.batch_size, device=batch.device)
        route = build_route(track[rows, ego], heading[rows, ego, 0], batch.maps)
        return cls(batch, track, mask, heading, sizes, ego, adv, route, hist_len)

    @property
    def num_frames(self) -> int:
        return self.track.shape[2]

    def with_history(self, hist: Tensor, heading: Tensor) -> World:
        """The world in which the agents drove histories hist [B, N, h, 2] / heading [B, N, h] over the
        last h history frames (an attacked batch's history; only the adversary's rows differ)."""
        h, end = hist.shape[2], self.batch.hist_len
        track = self.track.clone()
        head = self.heading.clone()
        track[:, :, end - h : end] = hist
        head[:, :, end - h : end] = heading
        return dataclasses.replace(self, track=track, heading=head)

    def window(self, frame: int, ego_track: Tensor, ego_heading: Tensor) -> SceneBatch:
        """The predictor's input at `frame`: the H frames up to it, with the ego where it has driven
        (ego_track [B, F, 2], ego_heading [B, F]); agents not observed in the window are left out."""
        b, n = self.batch.agent_mask.shape
        h, t = self.hist_len, self.batch.fut_len
        if frame - h + 1 < 0:
            raise ValueError(f"frame {frame} has fewer than {h} history frames in the world")
        onehot = torch.arange(n, device=self.track.device)[None] == self.ego[:, None]  # [B, N]
        track = torch.where(onehot[..., None, None], ego_track[:, None], self.track)
        heading = torch.where(onehot[..., None], ego_heading[:, None], self.heading)
        lo, hi = frame - h + 1, frame + 1
        fut = track[:, :, hi : hi + t]
        fut_mask = self.mask[:, :, hi : hi + t]
        missing = t - fut.shape[2]
        if missing > 0:  # beyond the track: padding (the predictor does not read the future)
            fut = torch.cat([fut, fut[:, :, -1:].expand(-1, -1, missing, -1)], 2)
            fut_mask = torch.cat([fut_mask, torch.zeros_like(fut_mask[:, :, :1]).expand(-1, -1, missing)], 2)
        hist_mask = self.mask[:, :, lo:hi]
        present = self.batch.agent_mask & hist_mask[..., -1]
        return self.batch.replace(
            hist=track[:, :, lo:hi],
            hist_mask=hist_mask & present[..., None],
            heading=heading[:, :, lo:hi],
            fut=fut,
            fut_mask=fut_mask & present[..., None],
            agent_mask=present,
            pred_mask=self.batch.pred_mask & present,
            dense=None,
        )

    def ego_start(self, frame: int) -> Tensor:
        """The logged ego state [B, 4] (x, y, heading, speed) at `frame`."""
        rows = torch.arange(len(self.ego), device=self.ego.device)
        pos = self.track[rows, self.ego]
        speed = (pos[:, frame] - pos[:, frame - 1]).norm(dim=-1) / self.batch.dt
        return torch.cat([pos[:, frame], self.heading[rows, self.ego, frame, None], speed[:, None]], -1)


@dataclass(frozen=True)
class Rollout:
    states: Tensor  # [B, steps + 1, 4] executed ego states from the start frame
    start: int  # start frame index
    predictor_calls: int


def simulate(
    world: World,
    predictor: nn.Module,
    planner: Planner,
    start: int,
    steps: int,
    replan: bool,
    num_samples: int,
) -> Rollout:
    """Drive the ego from frame `start` for `steps` steps (module docstring); batched over scenes."""
    if start + steps >= world.num_frames + 1:
        raise ValueError(f"rollout of {steps} steps from frame {start} leaves the {world.num_frames} frames")
    b = len(world.ego)
    rows = torch.arange(b, device=world.ego.device)
    ego_track = world.track[rows, world.ego].clone()  # [B, F, 2]: logged, then overwritten as driven
    ego_heading = world.heading[rows, world.ego].clone()
    state = world.ego_start(start)
    target = state[:, 3].clone()  # the free-road target speed: the ego's speed at the start, held
    route = world.route.geometry()  # the planners see the route's path, not the logged progress
    executed, plan, calls, j = [state], None, 0, 0
    for k in range(steps):
        if plan is None or replan:
            window = world.window(start + k, ego_track, ego_heading)
            with torch.no_grad():
                samples = predictor(window, num_samples=num_samples).samples
            calls += 1
            agents = torch.arange(window.num_agents, device=rows.device)
            others = window.agent_mask & (agents[None] != world.ego[:, None])
            plan = planner(
                PlanningInput(
                    state=state,
                    frame=start + k,
                    samples=samples.detach(),
                    agents=others,
                    current=window.current,
                    current_heading=window.heading[:, :, -1],
                    sizes=world.sizes,
                    ego_size=world.sizes[rows, world.ego],
                    route=route,
                    maps=world.batch.maps,
                    dt=world.batch.dt,
                    target_speed=target,
                )
            )
            j = 0
        j += 1
        state = plan[:, j]
        executed.append(state)
        frame = start + k + 1
        if frame < world.num_frames:
            ego_track[:, frame] = state[:, :2]
            ego_heading[:, frame] = state[:, 2]
    return Rollout(states=torch.stack(executed, 1), start=start, predictor_calls=calls)


def events(world: World, rollout: Rollout, substeps: int = 5) -> dict[str, Tensor]:
    """Per scene [B]: collision (bool), collision_time (s after the start; nan), collision_agent (index;
    -1), collision_adv (with the adversarial agent), collision_rear (the other agent's centre behind the
    ego's: it ran into the ego from behind), offroad, offroad_time, hard_brake, min_acc."""
    states, start = rollout.states, rollout.start
    b, j = states.shape[:2]
    n = world.track.shape[1]
    dt = world.batch.dt
    frames = slice(start, start + j)
    pos = world.track[:, :, frames]  # [B, N, J, 2]
    mask = world.mask[:, :, frames]
    head = world.heading[:, :, frames]
    if pos.shape[2] < j:
        raise ValueError(f"rollout of {j - 1} steps from frame {start} is longer than the world's track")
    ego_pos = interpolate_steps(states[:, None, :, :2], substeps, dim=2)  # [B, 1, J', 2]
    ego_head = interpolate_steps(states[:, None, :, 2], substeps, dim=2, angle=True)
    agent_pos = interpolate_steps(pos, substeps, dim=2)
    agent_head = interpolate_steps(head, substeps, dim=2, angle=True)
    seen = mask[:, :, :-1] & mask[:, :, 1:]
    seen = torch.cat([seen.repeat_interleave(substeps, 2), mask[:, :, -1:]], 2)  # [B, N, J']
    rows = torch.arange(b, device=states.device)
    ego_size = world.sizes[rows, world.ego][:, None, None]
    overlap = boxes_overlap(
        ego_pos, ego_head, ego_size, agent_pos, agent_head, world.sizes[:, :, None]
    )  # [B, N, J']
    others = world.batch.agent_mask & (torch.arange(n, device=states.device)[None] != world.ego[:, None])
    at_start = overlap[..., 0] & mask[:, :, 0]
    hit = overlap & seen & (others & ~at_start)[..., None]
    hit[..., 0] = False
    any_t = hit.any(1)  # [B, J']
    collision = any_t.any(1)
    first = torch.argmax(any_t.to(torch.int8), 1)
    agent = torch.argmax(hit[rows, :, first].to(torch.int8), 1)
    time = first.to(states.dtype) * dt / substeps
    rel = agent_pos[rows, agent, first] - ego_pos[rows, 0, first]  # [B, 2]
    fwd = torch.stack([torch.cos(ego_head[rows, 0, first]), torch.sin(ego_head[rows, 0, first])], -1)
    rear = collision & ((rel * fwd).sum(-1) < 0)  # the other box's centre behind the ego's
    nan = torch.full_like(time, float("nan"))
    if world.batch.maps is not None:
        off = ~world.batch.maps.is_drivable(states[:, 1:, :2])  # [B, J-1]
    else:
        off = torch.zeros_like(states[:, 1:, 0], dtype=torch.bool)
    offroad = off.any(1)
    off_first = torch.argmax(off.to(torch.int8), 1)
    acc = torch.diff(states[..., 3], dim=1) / dt
    return {
        "collision": collision,
        "collision_time": torch.where(collision, time, nan),
        "collision_agent": torch.where(collision, agent, torch.full_like(agent, -1)),
        "collision_adv": collision & (agent == world.adv),
        "collision_rear": rear,
        "offroad": offroad,
        "offroad_time": torch.where(offroad, (off_first + 1).to(states.dtype) * dt, nan),
        "hard_brake": (acc < HARD_BRAKE).any(1),
        "min_acc": acc.amin(1),
    }
