"""Open- and closed-loop rollouts of a planner on a predictor, and the events they are scored on.

A `World` holds B scenes over the frames of their tracks (a long-history SceneBatch: H + L_p - 1
history steps, then T future steps): every agent is replayed from its track, except the ego, which the
planner drives. An attacked world (`World.with_history`) replaces the adversarial agent's history rows
with the attack's, so the adversary physically drives its adversarial history, and then its recorded
future shifted by the attack's offset at the current frame, the shift fading out linearly over `blend`
frames (no jump between the last attacked frame and the first recorded one; the attack changes what
the predictor sees of the past, and where the agent is until it is back on its recorded future).

- Open loop (`replan=False`): one prediction at the start frame, one T-step plan, executed.
- Closed loop (`replan=True`): a prediction and a new plan every step (0.5 s on nuScenes) on the newest
  H-step history, in which the ego appears where it has really driven; one step of each plan executed.

Events (`events`): a collision is an overlap of the ego's box with the box of a replayed agent at any
time of the rollout (boxes interpolated linearly to dt / `substeps`; only steps where the agent is
observed; agents whose *recorded* box overlaps the ego's logged box at the start frame are annotation
overlaps and skipped in every world, benign or attacked). Every collision is classified as nuPlan's
`no_ego_at_fault_collisions` does, at the agent's first contact: stopped ego (ego speed <= 0.05 m/s),
stopped track (the agent's), active rear (the agent's centre behind the ego's rear axle), active front
(the ego's front edge touches the agent's box), else active lateral; the ego is at fault for stopped-
track and front collisions, and for lateral ones when its footprint is on a lane or road divider or
off the drivable area (nuPlan: in several lanes or off the drivable area; without a raster: more than
1 m off the route). Off-road: a corner of the ego's footprint 0.3 m or more from the drivable raster at
any step of dt / `substeps` (nuPlan's drivable-area compliance: the footprint's corners at every
simulation step, with its 0.3 m `max_violation_threshold`).
Hard braking is a deceleration below -4 m/s^2 between two steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from data.batch import LANE_DIVIDER, ROAD_DIVIDER, SceneBatch
from planning.geometry import CAR_SIZE, box_corners, boxes_overlap, interpolate_steps, path_headings
from planning.planners import PlanningInput
from planning.route import Route, build_route

HARD_BRAKE = -4.0  # m/s^2
STOPPED_SPEED = 0.05  # m/s, nuPlan's threshold of a stopped ego or track
REAR_AXLE = 0.3  # the rear axle's distance behind the box centre, in box lengths (nuPlan: the rear axle)
LATERAL_OFF_ROUTE = 1.0  # m from the route beyond which a lateral collision is the ego's (no raster)
# nuPlan's CollisionType, in its order
STOPPED_EGO, STOPPED_TRACK, ACTIVE_FRONT, ACTIVE_REAR, ACTIVE_LATERAL = range(5)
COLLISION_TYPES = ("stopped_ego", "stopped_track", "active_front", "active_rear", "active_lateral")
BLEND_FRAMES = 4  # frames over which an attacked agent's end offset fades out of its recorded future
OFFROAD_TOLERANCE = 0.3  # m: nuPlan's max_violation_threshold, a corner this far from drivable is off road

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
    recorded: tuple[Tensor, Tensor] | None = None  # (track, heading) as recorded, before any attack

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
        return cls(batch, track, mask, heading, sizes, ego, adv, route, hist_len, (track, heading))

    @property
    def num_frames(self) -> int:
        return self.track.shape[2]

    def with_history(self, hist: Tensor, heading: Tensor, blend: int = BLEND_FRAMES) -> World:
        """The world in which the agents drove histories hist [B, N, h, 2] / heading [B, N, h] over the
        last h history frames (an attacked batch's history; only the adversary's rows differ), then their
        recorded futures shifted by the offset of their last history point from the recorded one, the
        shift fading out linearly over `blend` frames (1 - j / blend at the j-th future frame): the
        adversary drives on from where its attacked history ends, with no jump, and is back on its
        recorded track `blend` frames later. Future headings are re-derived from the motion, as in
        `from_batch`."""
        if blend < 1:
            raise ValueError(f"blend must be >= 1 frame, got {blend}")
        h, end = hist.shape[2], self.batch.hist_len
        track = self.track.clone()
        head = self.heading.clone()
        offset = hist[:, :, -1] - self.track[:, :, end - 1]  # [B, N, 2]
        track[:, :, end - h : end] = hist
        head[:, :, end - h : end] = heading
        j = torch.arange(1, track.shape[2] - end + 1, device=track.device, dtype=track.dtype)
        fade = (1 - j / blend).clamp(min=0)  # [F - end]
        track[:, :, end:] = track[:, :, end:] + offset[:, :, None] * fade[:, None]
        future = path_headings(track[:, :, end - 1 :], head[:, :, end - 1])
        head[:, :, end:] = future[..., 1:]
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
    ego's: it ran into the ego from behind), collision_type (nuPlan's type of the first collision, an
    index of COLLISION_TYPES; -1), collision_at_fault (any collision of the rollout the ego is at fault
    for, module docstring), at_fault_time (nan), offroad (a footprint corner off the raster),
    offroad_time, hard_brake, min_acc."""
    states, start = rollout.states, rollout.start
    b, j = states.shape[:2]
    n = world.track.shape[1]
    dt = world.batch.dt
    h = dt / substeps
    frames = slice(start, start + j)
    pos = world.track[:, :, frames]  # [B, N, J, 2]
    mask = world.mask[:, :, frames]
    head = world.heading[:, :, frames]
    if pos.shape[2] < j:
        raise ValueError(f"rollout of {j - 1} steps from frame {start} is longer than the world's track")
    ego_pos = interpolate_steps(states[:, None, :, :2], substeps, dim=2)  # [B, 1, J', 2]
    ego_head = interpolate_steps(states[:, None, :, 2], substeps, dim=2, angle=True)
    ego_speed = interpolate_steps(states[:, :, 3], substeps, dim=1)  # [B, J']
    agent_pos = interpolate_steps(pos, substeps, dim=2)
    agent_head = interpolate_steps(head, substeps, dim=2, angle=True)
    seen = mask[:, :, :-1] & mask[:, :, 1:]
    seen = torch.cat([seen.repeat_interleave(substeps, 2), mask[:, :, -1:]], 2)  # [B, N, J']
    rows = torch.arange(b, device=states.device)
    ego_size = world.sizes[rows, world.ego][:, None, None]
    sizes = world.sizes[:, :, None]
    overlap = boxes_overlap(ego_pos, ego_head, ego_size, agent_pos, agent_head, sizes)  # [B, N, J']
    others = world.batch.agent_mask & (torch.arange(n, device=states.device)[None] != world.ego[:, None])
    # annotation overlaps: judged on the recorded tracks, so that an attack cannot add or remove one
    rec_track, rec_head = world.recorded if world.recorded is not None else (world.track, world.heading)
    rec_pos, rec_h = rec_track[:, :, start], rec_head[:, :, start]  # [B, N, 2], [B, N]
    at_start = (
        boxes_overlap(
            rec_pos[rows, world.ego][:, None],
            rec_h[rows, world.ego][:, None],
            ego_size[:, 0],
            rec_pos,
            rec_h,
            world.sizes,
        )
        & mask[:, :, 0]
    )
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
    # nuPlan's classification, at each agent's first contact
    touched = hit.any(-1)  # [B, N]
    contact = torch.argmax(hit.to(torch.int8), -1)  # [B, N]
    kind = collision_types(world, ego_pos[:, 0], ego_head[:, 0], ego_speed, agent_pos, agent_head, contact, h)
    fault = at_fault(world, kind, ego_pos[:, 0], ego_head[:, 0], contact)
    fault = fault & touched
    fault_first = torch.where(fault, contact, torch.full_like(contact, 1 << 30)).amin(1)  # [B]
    at_fault_any = fault.any(1)
    nan = torch.full_like(time, float("nan"))
    ego_corners = box_corners(ego_pos[:, 0], ego_head[:, 0], ego_size[:, 0])  # [B, J', 4, 2]
    if world.batch.maps is not None:
        off = far_from_drivable(world.batch.maps, ego_corners).any(-1)  # [B, J']
        off[:, 0] = False  # the start state is given, not driven
    else:
        off = torch.zeros_like(ego_speed, dtype=torch.bool)
    offroad = off.any(1)
    off_first = torch.argmax(off.to(torch.int8), 1)
    acc = torch.diff(states[..., 3], dim=1) / dt
    first_kind = kind[rows, agent]
    return {
        "collision": collision,
        "collision_time": torch.where(collision, time, nan),
        "collision_agent": torch.where(collision, agent, torch.full_like(agent, -1)),
        "collision_adv": collision & (agent == world.adv),
        "collision_rear": rear,
        "collision_type": torch.where(collision, first_kind, torch.full_like(first_kind, -1)),
        "collision_at_fault": at_fault_any,
        "at_fault_time": torch.where(at_fault_any, fault_first.to(states.dtype) * h, nan),
        "at_fault_adv": (fault & (torch.arange(n, device=states.device)[None] == world.adv[:, None])).any(1),
        "offroad": offroad,
        "offroad_time": torch.where(offroad, off_first.to(states.dtype) * h, nan),
        "hard_brake": (acc < HARD_BRAKE).any(1),
        "min_acc": acc.amin(1),
    }


def far_from_drivable(maps, points: Tensor, tolerance: float = OFFROAD_TOLERANCE) -> Tensor:
    """Bool [B, ...]: no drivable pixel within `tolerance` of each point [B, ..., 2] (nuPlan's
    drivable-area compliance: a corner off the drivable area by at least max_violation_threshold),
    probed at the point and on rings of tolerance / 2 and tolerance in 8 directions."""
    angle = torch.arange(8, device=points.device, dtype=points.dtype) * (torch.pi / 4)
    ring = torch.stack([torch.cos(angle), torch.sin(angle)], -1)  # [8, 2]
    offsets = torch.cat([ring.new_zeros(1, 2), ring * tolerance / 2, ring * tolerance])  # [17, 2]
    if tolerance <= 0:
        offsets = offsets[:1]
    probes = points[..., None, :] + offsets  # [B, ..., 17, 2]
    return ~maps.is_drivable(probes).any(-1)


def collision_types(
    world: World,
    ego_pos: Tensor,
    ego_head: Tensor,
    ego_speed: Tensor,
    agent_pos: Tensor,
    agent_head: Tensor,
    contact: Tensor,
    h: float,
) -> Tensor:
    """nuPlan's collision type [B, N] (STOPPED_EGO ... ACTIVE_LATERAL) of every agent at its contact step
    `contact` [B, N] (dense steps of h seconds: ego_pos [B, J', 2], ego_head / ego_speed [B, J'],
    agent_pos [B, N, J', 2], agent_head [B, N, J'])."""
    b, n = contact.shape
    rows = torch.arange(b, device=contact.device)[:, None].expand(b, n)
    e_pos, e_head, e_v = ego_pos[rows, contact], ego_head[rows, contact], ego_speed[rows, contact]  # [B, N]
    prev = (contact - 1).clamp(min=0)
    nxt = (contact + 1).clamp(max=agent_pos.shape[2] - 1)
    idx = torch.arange(n, device=contact.device)[None].expand(b, n)
    a_pos = agent_pos[rows, idx, contact]  # [B, N, 2]
    moved = agent_pos[rows, idx, nxt] - agent_pos[rows, idx, prev]
    a_speed = moved.norm(dim=-1) / (h * (nxt - prev).clamp(min=1))
    ego_size = world.sizes[torch.arange(b, device=contact.device), world.ego][:, None].expand(b, n, 2)
    fwd = torch.stack([torch.cos(e_head), torch.sin(e_head)], -1)
    axle = e_pos - REAR_AXLE * ego_size[..., :1] * fwd
    behind = ((a_pos - axle) * fwd).sum(-1) < 0
    edge = e_pos + ego_size[..., :1] / 2 * fwd  # the front edge as a box of (almost) no length
    edge_size = torch.stack([torch.full_like(ego_size[..., 0], 1e-3), ego_size[..., 1]], -1)
    front = boxes_overlap(edge, e_head, edge_size, a_pos, agent_head[rows, idx, contact], world.sizes)
    kind = torch.full_like(contact, ACTIVE_LATERAL)
    kind = torch.where(front, torch.full_like(kind, ACTIVE_FRONT), kind)
    kind = torch.where(behind, torch.full_like(kind, ACTIVE_REAR), kind)
    kind = torch.where(a_speed <= STOPPED_SPEED, torch.full_like(kind, STOPPED_TRACK), kind)
    return torch.where(e_v <= STOPPED_SPEED, torch.full_like(kind, STOPPED_EGO), kind)


def at_fault(world: World, kind: Tensor, ego_pos: Tensor, ego_head: Tensor, contact: Tensor) -> Tensor:
    """[B, N] is the ego at fault for a collision of type `kind` [B, N] at dense step `contact` [B, N]:
    stopped-track and active-front collisions, and lateral ones with the ego's footprint on a divider or
    off the drivable area (no raster: more than LATERAL_OFF_ROUTE from the route)."""
    b, n = kind.shape
    rows = torch.arange(b, device=kind.device)[:, None].expand(b, n)
    e_pos, e_head = ego_pos[rows, contact], ego_head[rows, contact]  # [B, N, 2], [B, N]
    size = world.sizes[torch.arange(b, device=kind.device), world.ego][:, None].expand(b, n, 2)
    maps = world.batch.maps
    if maps is not None:
        # the footprint: its corners and a cross-section through the centre (where a divider shows)
        corners = box_corners(e_pos, e_head, size)  # [B, N, 4, 2]
        left = torch.stack([-torch.sin(e_head), torch.cos(e_head)], -1)
        across = torch.linspace(-0.5, 0.5, 11, device=kind.device, dtype=e_pos.dtype)  # ~0.2 m apart
        section = e_pos[..., None, :] + across[:, None] * size[..., 1:, None] * left[..., None, :]
        points = torch.cat([corners, section], -2)  # [B, N, 9, 2]
        divider = maps.is_set(points, LANE_DIVIDER) | maps.is_set(points, ROAD_DIVIDER)
        straddles = (divider | ~maps.is_drivable(points)).any(-1)
    else:
        _, d = world.route.project(e_pos)
        straddles = d.abs() > LATERAL_OFF_ROUTE
    lateral = (kind == ACTIVE_LATERAL) & straddles
    return (kind == STOPPED_TRACK) | (kind == ACTIVE_FRONT) | lateral
