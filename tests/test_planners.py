"""Planners and rollouts (planning/) on scripted straight-road scenes with scripted predictors."""

import functools

import pytest
import torch

from data.batch import DRIVABLE, LANE_DIVIDER, VEHICLE, RasterMap, SceneBatch
from models.base import Prediction
from planning.geometry import box_corners
from planning.planners import LatticeMPCPlanner, RuleBasedPlanner
from planning.rollout import Rollout, World, events, simulate
from planning.route import build_route

DT = 0.5
H, LP, T = 4, 6, 12  # predictor history, consecutive frames, future
HL = H + LP - 1  # long history of a world
OPEN, CLOSED = HL - 1, H - 1  # start frames of the two loops
LANE = -1.75  # ego lane centre: a two-lane road y in [-3.5, 3.5], lane divider at y = 0
SCALE = 3.0


def road_maps(b: int) -> RasterMap:
    """A straight two-lane road along x (x in [-60, 180), y in [-3.5, 3.5]) with its lane divider."""
    rows, cols = 720, 120
    image = torch.zeros(b, 3, rows, cols, dtype=torch.uint8)
    y = -20.0 + torch.arange(cols) / SCALE
    image[:, DRIVABLE, :, (y >= -3.5) & (y <= 3.5)] = 255
    image[:, LANE_DIVIDER, :, y.abs() < 0.2] = 255
    return RasterMap(
        image=image,
        corner=torch.tensor([[-60.0, -20.0]] * b),
        size=torch.tensor([[rows, cols]] * b),
        scale=SCALE,
    )


def scene(tracks: torch.Tensor) -> SceneBatch:
    """Scenes of vehicles with tracks [B, N, HL + T, 2] (current frame HL - 1), all observed."""
    b, n, _, _ = tracks.shape
    d = tracks[:, :, 1:] - tracks[:, :, :-1]
    heading = torch.atan2(d[..., 1], d[..., 0])
    heading = torch.cat([heading[:, :, :1], heading], 2)
    ones = torch.ones(b, n, dtype=torch.bool)
    return SceneBatch(
        hist=tracks[:, :, :HL].contiguous(),
        hist_mask=ones[..., None].expand(b, n, HL).clone(),
        fut=tracks[:, :, HL:].contiguous(),
        fut_mask=ones[..., None].expand(b, n, T).clone(),
        agent_mask=ones,
        pred_mask=ones.clone(),
        heading=heading[:, :, :HL].contiguous(),
        agent_type=torch.full((b, n), VEHICLE),
        origin=torch.zeros(b, 2),
        dt=DT,
        maps=road_maps(b),
        agent_id=torch.arange(n).expand(b, n).clone(),
        scene_name=[f"road-{i}" for i in range(b)],
        frame=torch.zeros(b, dtype=torch.long),
    )


def straight(x_now: float, y: float, speed: float) -> torch.Tensor:
    """[HL + T, 2] constant speed along x, at x_now in the current frame."""
    t = (torch.arange(HL + T, dtype=torch.float32) - (HL - 1)) * DT
    return torch.stack([x_now + speed * t, torch.full_like(t, y)], -1)


def braking(x_now: float, y: float, speed: float, decel: float) -> torch.Tensor:
    """[HL + T, 2] constant speed until the current frame, then braking at `decel` to a stop."""
    track = straight(x_now, y, speed)
    v = (speed - decel * DT * torch.arange(1, T + 1)).clamp(min=0)
    prev = torch.cat([torch.tensor([speed]), v[:-1]])
    track[HL:, 0] = x_now + torch.cumsum((prev + v) / 2 * DT, 0)
    return track


def leader_scene() -> World:
    """The ego at 10 m/s in its lane (its log drives on at 10 m/s); 25 m ahead a leader brakes to a stop."""
    tracks = torch.stack([straight(0.0, LANE, 10.0), braking(25.0, LANE, 10.0, 5.0)])[None]
    batch = scene(tracks)
    return World.from_batch(batch, torch.tensor([0]), torch.tensor([1]), H)


def crossing_scene() -> World:
    """The ego at 10 m/s in its lane; a car crosses the road at x = 30 m at 8 m/s, reaching the ego's lane
    centre 3 s after the current frame, just when the ego (its log drives on at 10 m/s) gets there."""
    t = (torch.arange(HL + T, dtype=torch.float32) - (HL - 1)) * DT
    crossing = torch.stack([torch.full_like(t, 30.0), LANE + 8.0 * (t - 3.0)], -1)
    batch = scene(torch.stack([straight(0.0, LANE, 10.0), crossing])[None])
    return World.from_batch(batch, torch.tensor([0]), torch.tensor([1]), H)


class Truth(torch.nn.Module):
    """Predicts the ground-truth future (the window's `fut`), K identical samples."""

    def forward(self, batch: SceneBatch, num_samples: int = 5) -> Prediction:
        return Prediction(samples=batch.fut[:, :, None].expand(-1, -1, num_samples, -1, -1).clone())


class Standing(torch.nn.Module):
    """The wrong prediction an attack would cause here: every agent stops where it is."""

    def forward(self, batch: SceneBatch, num_samples: int = 5) -> Prediction:
        fut = batch.hist[:, :, -1, None].expand(-1, -1, batch.fut_len, -1)
        return Prediction(samples=fut[:, :, None].expand(-1, -1, num_samples, -1, -1).clone())


class Extrapolating(torch.nn.Module):
    """Constant velocity from the last two history steps (reads the history only)."""

    def forward(self, batch: SceneBatch, num_samples: int = 5) -> Prediction:
        last, prev = batch.hist[:, :, -1], batch.hist[:, :, -2]
        steps = torch.arange(1, batch.fut_len + 1, dtype=last.dtype)[:, None]
        fut = last[:, :, None] + steps * (last - prev)[:, :, None]
        return Prediction(samples=fut[:, :, None].expand(-1, -1, num_samples, -1, -1).clone())


class Counting(torch.nn.Module):
    """Wraps a predictor; keeps every input batch."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner, self.inputs = inner, []

    def forward(self, batch: SceneBatch, num_samples: int = 5) -> Prediction:
        self.inputs.append(batch)
        return self.inner(batch, num_samples)


class Noisy(torch.nn.Module):
    """Ground truth plus Gaussian noise from the global RNG (a sampling predictor)."""

    def forward(self, batch: SceneBatch, num_samples: int = 5) -> Prediction:
        fut = batch.fut[:, :, None].expand(-1, -1, num_samples, -1, -1)
        return Prediction(samples=fut + 1.5 * torch.randn(fut.shape))


# 20 MPC iterations instead of 100: tracking is looser, the decisions under test are the lattice's
PLANNERS = {"rule_based": RuleBasedPlanner, "mpc": functools.partial(LatticeMPCPlanner, iterations=20)}
LOOPS = {"open": (OPEN, False), "closed": (CLOSED, True)}


@pytest.mark.parametrize("loop", LOOPS)
@pytest.mark.parametrize("name", PLANNERS)
def test_correct_prediction_avoids_the_collision_a_wrong_one_causes(name, loop):
    world = crossing_scene()
    start, replan = LOOPS[loop]
    planner = PLANNERS[name]()
    right = events(world, simulate(world, Truth(), planner, start, T, replan, 3))
    wrong = events(world, simulate(world, Standing(), planner, start, T, replan, 3))
    assert not bool(right["collision"][0])
    assert bool(wrong["collision"][0]) and int(wrong["collision_agent"][0]) == 1


def test_rule_based_never_leaves_a_straight_road_the_mpc_swerves():
    # predictions that call for swerving: oncoming cars in the ego's lane, cars cutting in from the left
    ego = straight(0.0, LANE, 10.0)
    others = [
        straight(60.0, LANE, -8.0),
        straight(30.0, 1.75, 6.0) + torch.tensor([0.0, -1.0]) * torch.linspace(0, 3.5, HL + T)[:, None],
        straight(15.0, LANE, 0.0),
        straight(45.0, 1.75, -10.0) + torch.tensor([0.0, -1.0]) * torch.linspace(0, 3.5, HL + T)[:, None],
    ]
    tracks = torch.stack([torch.stack([ego, o]) for o in others])  # [4, 2, F, 2]
    world = World.from_batch(
        scene(tracks), torch.zeros(4, dtype=torch.long), torch.ones(4, dtype=torch.long), H
    )
    for start, replan in LOOPS.values():
        rule = simulate(world, Truth(), RuleBasedPlanner(), start, T, replan, 3).states
        corners = box_corners(rule[..., :2], rule[..., 2], torch.tensor([4.6, 1.9]))
        assert bool(world.batch.maps.is_drivable(corners.flatten(1, 2)).all())
        assert float((rule[..., 1] - LANE).abs().max()) < 0.3  # in the middle of its lane
        mpc = simulate(world, Truth(), PLANNERS["mpc"](), start, T, replan, 3).states
        assert float((mpc[..., 1] - LANE).abs().max()) > 1.0  # the same predictions make the MPC swerve


@pytest.mark.parametrize("name", PLANNERS)
def test_planners_never_read_the_logged_speed(name):
    """Two logs with the same path and history that differ after the current frame (one drives on at
    10 m/s, one brakes to a stop): the planners' plans and rollouts are the same in both worlds, since
    nothing of the logged future but the route's geometry reaches them. A slower car drives ahead."""
    leader = straight(40.0, LANE, 6.0)
    worlds = [
        World.from_batch(scene(torch.stack([ego, leader])[None]), torch.tensor([0]), torch.tensor([1]), H)
        for ego in (straight(0.0, LANE, 10.0), braking(0.0, LANE, 10.0, 5.0))
    ]
    assert not torch.allclose(worlds[0].route.progress[0, OPEN:], worlds[1].route.progress[0, OPEN:])
    for start, replan in LOOPS.values():
        runs = [simulate(w, Extrapolating(), PLANNERS[name](), start, T, replan, 3).states for w in worlds]
        # the two routes' samples differ by rounding (their logs have other segments), which the MPC's
        # Adam steps amplify to up to 0.16 m (depending on the CPU's vector path); a planner that reads
        # the logged speed differs by metres
        assert torch.allclose(runs[0], runs[1], atol=0.5), (start, float((runs[0] - runs[1]).abs().max()))
        assert float(runs[0][0, -1, 3]) > 4.0  # it drove on behind the leader, not stopping as one log did


def test_closed_loop_requeries_the_predictor_on_each_new_history():
    world = leader_scene()
    for name, planner in PLANNERS.items():
        counting = Counting(Truth())
        run = simulate(world, counting, planner(), CLOSED, T, True, 3)
        assert len(counting.inputs) == T, name
        for k, window in enumerate(counting.inputs):
            # the ego appears where it has really driven, the leader where its track is at that frame
            assert torch.allclose(window.hist[0, 0, -1], run.states[0, k, :2]), (name, k)
            assert torch.equal(window.hist[0, 1], world.track[0, 1, CLOSED + k - H + 1 : CLOSED + k + 1])
        counting = Counting(Truth())
        simulate(world, counting, planner(), CLOSED, T, False, 3)
        assert len(counting.inputs) == 1


@pytest.mark.parametrize("name", PLANNERS)
def test_rollouts_are_deterministic_under_a_seed(name):
    world = crossing_scene()

    def run(seed: int) -> torch.Tensor:
        torch.manual_seed(seed)
        return simulate(world, Noisy(), PLANNERS[name](), CLOSED, T, True, 3).states

    first = run(0)
    assert torch.equal(first, run(0))
    assert not torch.equal(first, run(1))  # the predictor's draws do reach the plan


def test_events_match_hand_computed_times():
    tracks = torch.stack([straight(0.0, LANE, 10.0), straight(30.0, LANE, 0.0)])[None]
    world = World.from_batch(scene(tracks), torch.tensor([0]), torch.tensor([-1]), H)
    t = torch.arange(T + 1, dtype=torch.float32) * DT
    # into a parked car (both 4.6 m long): contact when the ego's centre passes 30 - 4.6 = 25.4 m, t = 2.54 s
    states = torch.stack(
        [10.0 * t, torch.full_like(t, LANE), torch.zeros_like(t), torch.full_like(t, 10.0)], -1
    )
    ev = events(world, Rollout(states=states[None], start=OPEN, predictor_calls=1))
    assert bool(ev["collision"][0]) and int(ev["collision_agent"][0]) == 1
    assert float(ev["collision_time"][0]) == pytest.approx(2.6)  # the first 0.1 s step after contact
    assert not bool(ev["offroad"][0]) and not bool(ev["hard_brake"][0])
    # drifting right at 1 m/s from the lane centre (heading 0): the footprint's right corners (0.95 m
    # right of the centre) are 0.3 m (nuPlan's tolerance) beyond the road's edge (y < -3.5 - 0.3, the
    # raster's nearest pixel) after 1.1 s, so off road at the first 0.1 s step after it, 1.2 s (the
    # centre: 2.1 s with the tolerance, 1.8 s without, 2.0 s at the 0.5 s steps; a corner without the
    # tolerance: 0.9 s); braking 10 -> 7 m/s in one step is -6 m/s^2
    drift = states.clone()
    drift[:, 0] = 2.0 * t
    drift[:, 1] = LANE - t
    drift[3:, 3] = 7.0
    ev = events(world, Rollout(states=drift[None], start=OPEN, predictor_calls=1))
    assert not bool(ev["collision"][0])
    assert bool(ev["offroad"][0]) and float(ev["offroad_time"][0]) == pytest.approx(1.2)
    assert bool(ev["hard_brake"][0]) and float(ev["min_acc"][0]) == pytest.approx(-6.0)


def test_route_moves_to_the_lane_centre_of_the_raster():
    track = straight(0.0, LANE + 0.8, 10.0)[None]  # the log drives 0.8 m left of its lane centre
    heading = torch.zeros(1)
    on_raster = build_route(track, heading, road_maps(1))
    logged = build_route(track, heading, None)
    inside = slice(10, 150)  # away from the ends of the smoothing window
    assert float((on_raster.points[0, inside, 1] - LANE).abs().max()) < 0.25
    assert float((logged.points[0, inside, 1] - (LANE + 0.8)).abs().max()) < 1e-4
    s, d = on_raster.project(track)
    assert torch.allclose(on_raster.progress[0], s[0]) and float(d.abs().max()) < 1.0


def test_entry_point_writes_the_table_and_per_scene_records(tmp_path):
    """`python -m benchmarks.planning` end to end on the generator (constant velocity, 2-step attacks):
    every planner x loop x row of its loop runs on every selected scene, and the outputs exist."""
    import json

    from benchmarks.planning import evaluate
    from tests.helpers import compose_config

    overrides = [
        "data=synthetic",
        "data.num_test=8",
        "num_scenes=3",
        "attacks=[none,opt_init,sequential]",
        "+attack_overrides.opt_init.steps=2",
        "+attack_overrides.sequential.steps=2",
        "logger=none",
    ]
    cfg = compose_config("planning", overrides, output_dir=tmp_path)
    evaluate(cfg)
    result = json.loads((tmp_path / "planning.json").read_text())
    runs = [
        f"{p}/{loop}/{a}"
        for p in ("rule_based", "mpc")
        for loop, attacks in (("open", ("none", "opt_init")), ("closed", ("none", "sequential")))
        for a in attacks
    ]
    assert sorted(result["runs"]) == sorted(runs)
    assert len(result["scenes"]) == 3
    records = result["records"]
    assert len(records) == len(runs) * 3
    calls = {r["run"].split("/")[1]: r["predictor_calls"] for r in records}
    assert calls["open"] == 1 and calls["closed"] == cfg.data.fut_len  # the closed loop replans every step
    # the attacked worlds are the attacks' (the adversary drives its adversarial history), the benign
    # world the recorded one: a benchmark that ran every row on the benign world fails here
    for r in records:
        attack = r["run"].split("/")[2]
        assert (r["adv_shift"] > 1e-3) == (attack != "none"), r
    starts = {r["run"].split("/")[1]: r["first_frame"] for r in records}
    assert starts == {"open": 0, "closed": -(cfg.num_frames - 1)}  # frames c.. and c - L_p + 1..
    for key, cell in result["intervals"].items():  # a CI for every count, a paired change if attacked
        assert set(cell) >= {"at_fault", "collisions", "offroad", "scenes"}
        for name in ("at_fault", "collisions", "offroad"):
            ci = cell[name]
            assert ci["lo"] <= ci["count"] <= ci["hi"] and ci["count"] == result["runs"][key][name]
            assert ("change" in ci) == (not key.endswith("/none"))
    table = (tmp_path / "planning.md").read_text()
    assert "| **At-fault collisions**" in table and "| Collisions, all |" in table and "| Off road |" in table
    assert "not comparable" in table  # the two loops' frames are stated


def scripted(x0: float, y: float, speed: float) -> torch.Tensor:
    """Ego states [T + 1, 4] driving along x at a constant speed and lateral position, heading 0."""
    t = torch.arange(T + 1, dtype=torch.float32) * DT
    return torch.stack(
        [x0 + speed * t, torch.full_like(t, y), torch.zeros_like(t), torch.full_like(t, speed)], -1
    )


def test_collisions_are_classified_as_nuplan_does_and_fault_follows_the_type():
    from planning.rollout import ACTIVE_FRONT, ACTIVE_LATERAL, ACTIVE_REAR, STOPPED_EGO, STOPPED_TRACK

    def cutting(y0: float) -> torch.Tensor:  # 1 m behind the ego, moving right at 1 m/s
        track = straight(-1.0, y0, 10.0)
        track[:, 1] = y0 - (torch.arange(HL + T, dtype=torch.float32) - (HL - 1)) * DT
        return track

    cases = {  # other agent, ego states, (type, at fault)
        "parked car ahead": (straight(30.0, LANE, 0.0), scripted(0.0, LANE, 10.0), (STOPPED_TRACK, True)),
        "slower leader": (straight(15.0, LANE, 3.0), scripted(0.0, LANE, 10.0), (ACTIVE_FRONT, True)),
        "follower, ego slow": (straight(-12.0, LANE, 10.0), scripted(0.0, LANE, 2.0), (ACTIVE_REAR, False)),
        "follower, ego stopped": (
            straight(-12.0, LANE, 10.0),
            scripted(0.0, LANE, 0.0),
            (STOPPED_EGO, False),
        ),
        "cut-in, ego in its lane": (cutting(1.75), scripted(0.0, LANE, 10.0), (ACTIVE_LATERAL, False)),
        "cut-in, ego on the divider": (cutting(2.5), scripted(0.0, -0.3, 10.0), (ACTIVE_LATERAL, True)),
    }
    tracks = torch.stack([torch.stack([straight(0.0, LANE, 10.0), other]) for other, _, _ in cases.values()])
    b = len(cases)
    world = World.from_batch(
        scene(tracks), torch.zeros(b, dtype=torch.long), torch.ones(b, dtype=torch.long), H
    )
    states = torch.stack([s for _, s, _ in cases.values()])
    ev = events(world, Rollout(states=states, start=OPEN, predictor_calls=1))
    assert bool(ev["collision"].all())
    for i, (name, (_, _, (kind, fault))) in enumerate(cases.items()):
        assert int(ev["collision_type"][i]) == kind, name
        assert bool(ev["collision_at_fault"][i]) == fault, name
        assert bool(ev["at_fault_adv"][i]) == fault, name  # agent 1 is the adversary here
    assert (
        bool(ev["collision_rear"][2]) and bool(ev["collision_rear"][3]) and not bool(ev["collision_rear"][1])
    )
    assert float(ev["at_fault_time"][1]) == pytest.approx(1.5)  # 15 - 7 t < 4.6: after 1.49 s


def test_attacked_history_joins_the_recorded_future_without_a_jump():
    world = leader_scene()
    end = HL  # first future frame
    hist = world.batch.hist.clone()
    hist[0, 1, -4:, 1] += torch.tensor([0.25, 0.5, 0.75, 1.0])  # an attack ending 1 m to the left
    attacked = world.with_history(hist, world.batch.heading)
    track, recorded = attacked.track[0, 1], world.track[0, 1]
    assert torch.equal(track[:end], hist[0, 1])  # it drives its adversarial history
    step, step_rec = track[1:] - track[:-1], recorded[1:] - recorded[:-1]
    # no step differs from the recorded one by more than the faded share of the offset (1 m / 4 frames);
    # splicing the history onto the recorded future would jump by the whole 1 m at frame end
    assert float((step - step_rec).norm(dim=-1)[end - 1 :].max()) <= 0.25 + 1e-5
    assert torch.allclose(track[end + 3 :], recorded[end + 3 :])  # back on its track after 4 frames
    assert torch.equal(attacked.track[0, 0], world.track[0, 0])  # the other agents are untouched
    assert torch.equal(attacked.recorded[0], world.track)  # the recorded tracks stay as recorded


def test_annotation_overlaps_are_judged_on_the_recorded_boxes_in_every_world():
    # scene 0: agent 1 recorded 2.5 m beside the ego (no overlap); the attack moves it 1 m towards the
    # ego at the start frame (overlap): a real collision of the attacked world, counted.
    # scene 1: agent 1 recorded overlapping the ego's box at the start (an annotation overlap); the
    # attack moves it 1 m away: still an annotation overlap, skipped in the attacked world too.
    ego = straight(0.0, LANE, 10.0)
    tracks = torch.stack([torch.stack([ego, straight(3.0, LANE + y, 10.0)]) for y in (2.5, 1.5)])
    world = World.from_batch(
        scene(tracks), torch.zeros(2, dtype=torch.long), torch.ones(2, dtype=torch.long), H
    )
    hist = world.batch.hist.clone()
    hist[0, 1, -1, 1] -= 1.0
    hist[1, 1, -1, 1] += 1.0
    attacked = world.with_history(hist, world.batch.heading)
    run = Rollout(states=torch.stack([scripted(0.0, LANE, 10.0)] * 2), start=OPEN, predictor_calls=1)
    benign, adv = events(world, run), events(attacked, run)
    assert not bool(benign["collision"].any())
    assert adv["collision"].tolist() == [True, False]
