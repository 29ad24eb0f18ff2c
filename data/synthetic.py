"""Built-in scene generator (`data=synthetic`): road layouts, their rasters, and bicycle-model traffic.

No files are needed and everything is deterministic by seed. `generate` builds `num_layouts` road layouts
(multi-lane straight roads, curved roads, signalised 4-way intersections; like the nuScenes locations they
are shared by many scenes), rasterises them in the nuScenes map representation, and drives 2-15 vehicles
per scene with the kinematic bicycle model at `sim_dt` (pure-pursuit lane following, IDM car following,
curvature speed limits, traffic signals, some stopped cars). After a warm-up the traffic is sampled every
`dt / sim_dt` steps into the nuScenes setting (H = 4 history frames including the current one, T = 12
future frames at 2 Hz); the dense states (x, y, heading, speed, acceleration, curvature) stay available.

The simulation is vectorised over all scenes and vehicles at once (arrays [S, V, ...], padded); only the
time steps are a Python loop. Traffic is right-hand.

Bicycle model (the one the attacks use), all right-hand sides at step j:
    v[j+1] = v[j] + a[j] dt,  theta[j+1] = theta[j] + v[j] kappa[j] dt,
    p[j+1] = p[j] + v[j] (cos theta[j], sin theta[j]) dt.
Dense row j holds the state at step j and the controls (a[j], kappa[j]) applied from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from data.batch import VEHICLE
from data.scenes import MapStore, Record
from data.tables import DataError

LAYOUT_KINDS = ("straight", "curved", "intersection")
SPLITS = ("train", "val", "test")

# Geometry.
LANE_WIDTH = 3.5  # m
ROUTE_STEP = 0.5  # m between route points
ROUTE_EXTENSION = 60.0  # m of straight continuation past each route end (never reached, never drawn)
MAP_SCALE = 3.0  # px per metre, as the nuScenes rasters
MAP_MARGIN = 5.0  # m of empty raster around a layout
LINE_WIDTH_PX = 2  # divider width in the raster

# Vehicles and controller.
ACCEL_BOUNDS = (-4.0, 2.0)  # m/s^2
CURVATURE_BOUND = 0.2  # 1/m
CURVATURE_RATE = 0.03  # 1/m per simulation step: steering cannot jump
VEHICLE_LENGTH = 4.5  # m, centre-to-centre distance at bumper contact
SPEED_RANGE = (5.0, 15.0)  # m/s, speed targets of moving vehicles (including their slow variation)
LATERAL_ACCEL = 2.5  # m/s^2, sets the speed limit on curves
CURVE_BRAKING = 1.5  # m/s^2, braking towards a lower curve speed limit
LOOKAHEAD_MIN, LOOKAHEAD_TIME = 5.0, 1.0  # pure pursuit lookahead max(5 m, 1 s * v)
CONE_RANGE, CONE_HALF_WIDTH = 10.0, 2.0  # m, short-range "something in my path" check
STOPPED_SHARE = 0.1  # share of vehicles that stand still (speed target 0)

# Scenes.
WARMUP_S = 4.0  # simulated before the recorded window, so initial transients are gone
SPAWN_GAP = 8.0  # m, minimum distance between vehicles at spawn
SPAWN_RADIUS = 70.0  # m, vehicles start this close to the scene's focus point (local scenes, as nuScenes')
FOCUS_SPREAD = 30.0  # m, focus point = layout centre (junction, road middle) + up to this much
SPAWN_TRIES = 30
END_MARGIN = 10.0  # m of route left over at the end of the simulation
SIGNAL_GREEN = (6.0, 12.0)  # s, green time per arm (one arm at a time, then all red)
SIGNAL_ALL_RED = 3.0  # s
SCORED_SHARE_MOVING, SCORED_SHARE_STOPPED = 0.85, 0.15
SIM_CHUNK = 256  # scenes simulated together


@dataclass
class Layout:
    """One road layout in world coordinates: the routes vehicles follow and the shapes its raster shows.

    Routes are polylines with points every ROUTE_STEP m in the driving direction. A route is a chain of
    lane segments (ids unique over all layouts); routes sharing a lane share its segment id, which is how
    vehicles on different routes find each other as leaders.
    """

    kind: str
    center: np.ndarray  # [2] the middle of the road or the junction centre
    routes: list[np.ndarray]  # each [P, 2]
    segments: list[list[int]]  # segment ids along each route
    segment_starts: list[list[float]]  # route arc length where each of those segments begins
    stop_s: list[float]  # arc length of the route's stop line, inf without a signal
    arm: list[int]  # signal group (incoming intersection arm) of the route, -1 without a signal
    spawn: list[list[tuple[float, float]]]  # arc-length intervals where vehicles may start
    drivable: list[np.ndarray]  # polygons [K, 2]
    curbs: list[tuple[np.ndarray, float]]  # (centre, radius) discs cut out of the drivable area
    road_dividers: list[np.ndarray]  # polylines between opposite directions
    lane_dividers: list[np.ndarray]  # polylines between lanes of one direction


# ----------------------------------------------------------------------------------------------------
# Layout building
# ----------------------------------------------------------------------------------------------------


def _resample(points: np.ndarray, step: float) -> np.ndarray:
    """Polyline [P, 2] -> points every `step` metres of arc length (the last one within `step` of the end)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    s = np.arange(0.0, cum[-1] + 1e-9, step)
    return np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], axis=1)


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _left_normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals [P, 2] of a polyline (from central differences)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _centerline(pieces: list[tuple[float, float]], step: float = 0.25) -> np.ndarray:
    """Road centreline from the origin heading +x, made of (length, curvature) pieces (lines and arcs)."""
    kappa = np.concatenate([np.full(max(int(round(length / step)), 1), k) for length, k in pieces])
    heading = np.concatenate([[0.0], np.cumsum(kappa * step)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    steps = step * np.stack([np.cos(mid), np.sin(mid)], axis=1)
    return np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def _connector(a0: np.ndarray, d0: np.ndarray, b0: np.ndarray, d1: np.ndarray) -> np.ndarray:
    """Path through a junction from a0 (heading d0) to b0 (heading d1).

    Parallel headings give a straight line; a 90-degree turn is straight + quarter arc + straight, the arc
    as large as fits between a0 and b0 (tangent to both lanes at equal distance from their crossing).
    """
    if abs(d0[0] * d1[1] - d0[1] * d1[0]) < 1e-6:
        return np.stack([a0, b0])
    t, u = np.linalg.solve(np.column_stack([d0, d1]), b0 - a0)  # a0 + t d0 = b0 - u d1 = corner
    corner = a0 + t * d0
    radius = min(t, u)
    side = math.copysign(1.0, d0[0] * d1[1] - d0[1] * d1[0])  # +1 left turn, -1 right turn
    start = corner - radius * d0
    centre = start + side * radius * np.array([-d0[1], d0[0]])
    angle0 = math.atan2(start[1] - centre[1], start[0] - centre[0])
    angles = angle0 + side * np.linspace(0.0, math.pi / 2, max(int(radius * math.pi / 2 / 0.25), 8))
    arc = centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.concatenate([a0[None], arc, b0[None]])


class _SegmentIds:
    """Global counter of lane-segment ids (unique over all layouts of one `generate` call)."""

    def __init__(self) -> None:
        self.next = 0

    def new(self) -> int:
        self.next += 1
        return self.next - 1


def road_layout(kind: str, center: np.ndarray, lanes_fwd: int, lanes_bwd: int, ids: _SegmentIds) -> Layout:
    """A two-way road along `center` (local frame): lanes_fwd lanes along it on its right, lanes_bwd back."""
    w = LANE_WIDTH
    normal = _left_normals(center)
    routes = [center - (i + 0.5) * w * normal for i in range(lanes_fwd)]
    routes += [(center + (i + 0.5) * w * normal)[::-1] for i in range(lanes_bwd)]
    routes = [_resample(r, ROUTE_STEP) for r in routes]
    polygon = np.concatenate([center + lanes_bwd * w * normal, (center - lanes_fwd * w * normal)[::-1]])
    lane_dividers = [center - i * w * normal for i in range(1, lanes_fwd)]
    lane_dividers += [center + i * w * normal for i in range(1, lanes_bwd)]
    return Layout(
        kind=kind,
        center=center[len(center) // 2],
        routes=routes,
        segments=[[ids.new()] for _ in routes],
        segment_starts=[[0.0] for _ in routes],
        stop_s=[math.inf] * len(routes),
        arm=[-1] * len(routes),
        spawn=[[(5.0, _length(r) - 5.0)] for r in routes],
        drivable=[polygon],
        curbs=[],
        road_dividers=[center],
        lane_dividers=lane_dividers,
    )


def straight_layout(rng: np.random.Generator, ids: _SegmentIds) -> Layout:
    """Straight multi-lane road, 1-3 lanes per direction, 260-340 m long."""
    length = rng.uniform(260.0, 340.0)
    lanes = rng.choice([1, 2, 3], size=2, p=[0.4, 0.4, 0.2])
    center = _centerline([(length, 0.0)])
    return road_layout("straight", center, int(lanes[0]), int(lanes[1]), ids)


def curved_layout(rng: np.random.Generator, ids: _SegmentIds) -> Layout:
    """Road of straights and one or two arcs (radius 35-120 m, 30-100 degrees), 1-2 lanes per direction."""
    pieces = [(rng.uniform(20.0, 60.0), 0.0)]
    for _ in range(rng.integers(1, 3)):
        radius = rng.uniform(35.0, 120.0)
        angle = math.radians(rng.uniform(30.0, 100.0))
        pieces += [(radius * angle, rng.choice([-1.0, 1.0]) / radius), (rng.uniform(15.0, 50.0), 0.0)]
    total = sum(length for length, _ in pieces)
    if total < 250.0:
        pieces.append((250.0 - total, 0.0))
    lanes = rng.choice([1, 2], size=2)
    return road_layout("curved", _centerline(pieces), int(lanes[0]), int(lanes[1]), ids)


def intersection_layout(rng: np.random.Generator, ids: _SegmentIds) -> Layout:
    """Signalised 4-way junction (local frame: road A along x, road B along y), 1-2 lanes per direction.

    Arm k points along u_k = (cos k pi/2, sin k pi/2). Each incoming lane continues straight; the curb lane
    also turns right and the innermost lane also turns left, into the corresponding lane of the exit arm.
    Corners are rounded with curb radius Rc; right turns run concentric with the curb.
    """
    w = LANE_WIDTH
    lanes = [int(n) for n in rng.choice([1, 2], size=2)]  # per direction, road A (arms 0, 2) and B (1, 3)
    half = [lanes[0] * w, lanes[1] * w]
    curb_radius = rng.uniform(6.0, 10.0)
    arm_length = rng.uniform(100.0, 130.0)
    edge = [half[1] + curb_radius, half[0] + curb_radius]  # junction edge along road A and road B
    u = [np.array([math.cos(k * math.pi / 2), math.sin(k * math.pi / 2)]).round(12) for k in range(4)]
    n = [np.array([-d[1], d[0]]) for d in u]
    arm_lanes = [lanes[k % 2] for k in range(4)]
    arm_edge = [edge[k % 2] for k in range(4)]

    def incoming(k: int, i: int) -> np.ndarray:
        off = (i + 0.5) * w * n[k]
        return np.stack([(arm_edge[k] + arm_length) * u[k] + off, arm_edge[k] * u[k] + off])

    def outgoing(k: int, i: int) -> np.ndarray:
        off = -(i + 0.5) * w * n[k]
        return np.stack([arm_edge[k] * u[k] + off, (arm_edge[k] + arm_length) * u[k] + off])

    in_ids = {(k, i): ids.new() for k in range(4) for i in range(arm_lanes[k])}
    out_ids = {(k, i): ids.new() for k in range(4) for i in range(arm_lanes[k])}
    layout = Layout("intersection", np.zeros(2), [], [], [], [], [], [], [], [], [], [])
    for k in range(4):
        for i in range(arm_lanes[k]):
            exits = [((k + 2) % 4, i)]
            if i == arm_lanes[k] - 1:
                exits.append(((k + 1) % 4, arm_lanes[(k + 1) % 4] - 1))  # right turn, curb lane to curb lane
            if i == 0:
                exits.append(((k + 3) % 4, 0))  # left turn, inner lane to inner lane
            for k_out, i_out in exits:
                a, b = incoming(k, i), outgoing(k_out, i_out)
                c = _connector(a[-1], -u[k], b[0], u[k_out])
                la, lc = _length(a), _length(c)
                route = _resample(np.concatenate([a, c[1:], b[1:]]), ROUTE_STEP)
                layout.routes.append(route)
                layout.segments.append([in_ids[(k, i)], ids.new(), out_ids[(k_out, i_out)]])
                layout.segment_starts.append([0.0, la, la + lc])
                layout.stop_s.append(la)
                layout.arm.append(k)
                layout.spawn.append([(5.0, la - 3.0), (la + lc + 3.0, _length(route) - 5.0)])
    for k in range(4):
        far = (arm_edge[k] + arm_length) * u[k]
        wk = arm_lanes[k] * w
        layout.drivable.append(np.stack([wk * n[k], far + wk * n[k], far - wk * n[k], -wk * n[k]]))
        near = arm_edge[k] * u[k]
        layout.road_dividers.append(np.stack([near, far]))
        for i in range(1, arm_lanes[k]):
            for sign in (1.0, -1.0):
                layout.lane_dividers.append(np.stack([near, far]) + sign * i * w * n[k])
    ex, ey = edge
    layout.drivable.append(np.array([[ex, ey], [-ex, ey], [-ex, -ey], [ex, -ey]]))
    layout.curbs = [(np.array([sx * ex, sy * ey]), curb_radius) for sx in (1, -1) for sy in (1, -1)]
    return layout


def place(layout: Layout, angle: float, offset: np.ndarray) -> Layout:
    """The layout rotated by `angle` and moved by `offset` (local frame -> world)."""
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    def tf(points: np.ndarray) -> np.ndarray:
        return points @ rot.T + offset

    return Layout(
        kind=layout.kind,
        center=tf(layout.center[None])[0],
        routes=[tf(r) for r in layout.routes],
        segments=layout.segments,
        segment_starts=layout.segment_starts,
        stop_s=layout.stop_s,
        arm=layout.arm,
        spawn=layout.spawn,
        drivable=[tf(p) for p in layout.drivable],
        curbs=[(tf(c[None])[0], r) for c, r in layout.curbs],
        road_dividers=[tf(p) for p in layout.road_dividers],
        lane_dividers=[tf(p) for p in layout.lane_dividers],
    )


def make_layouts(num_layouts: int, rng: np.random.Generator) -> list[Layout]:
    """`num_layouts` layouts cycling through LAYOUT_KINDS, each randomly oriented and placed in the world."""
    builders = {"straight": straight_layout, "curved": curved_layout, "intersection": intersection_layout}
    ids = _SegmentIds()
    layouts = []
    for m in range(num_layouts):
        local = builders[LAYOUT_KINDS[m % len(LAYOUT_KINDS)]](rng, ids)
        layouts.append(place(local, rng.uniform(-math.pi, math.pi), rng.uniform(-1000.0, 1000.0, size=2)))
    return layouts


# ----------------------------------------------------------------------------------------------------
# Rasterisation
# ----------------------------------------------------------------------------------------------------


def rasterize(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Layout -> (uint8 [3, rows, cols] raster with values 0/255, world corner of pixel (0, 0)).

    Channels: drivable area, road dividers, lane dividers (data.batch order). nuScenes convention: row
    r = (x - corner_x) * MAP_SCALE, column c = (y - corner_y) * MAP_SCALE, the pixel centre at integer
    (r, c). PIL addresses (column, row) with pixel centres at +0.5.
    """
    points = np.concatenate(layout.drivable)
    corner = points.min(axis=0) - MAP_MARGIN
    rows, cols = np.ceil((points.max(axis=0) + MAP_MARGIN - corner) * MAP_SCALE).astype(int) + 1

    def px(poly: np.ndarray) -> list[tuple[float, float]]:
        rc = (poly - corner) * MAP_SCALE + 0.5
        return list(zip(rc[:, 1].tolist(), rc[:, 0].tolist(), strict=True))

    channels = [Image.new("L", (int(cols), int(rows)), 0) for _ in range(3)]
    drivable = ImageDraw.Draw(channels[0])
    for poly in layout.drivable:
        drivable.polygon(px(poly), fill=255)
    for centre, radius in layout.curbs:
        (c, r), rad = px(centre[None])[0], radius * MAP_SCALE
        drivable.ellipse([c - rad, r - rad, c + rad, r + rad], fill=0)
    for channel, lines in ((1, layout.road_dividers), (2, layout.lane_dividers)):
        draw = ImageDraw.Draw(channels[channel])
        for line in lines:
            draw.line(px(line), fill=255, width=LINE_WIDTH_PX)
    image = np.stack([np.asarray(ch, dtype=np.uint8) for ch in channels])
    return np.where(image > 0, 255, 0).astype(np.uint8), corner


# ----------------------------------------------------------------------------------------------------
# Route table: all routes as padded arrays
# ----------------------------------------------------------------------------------------------------


@dataclass
class RouteTable:
    """All routes of all layouts, padded to a common length with a straight continuation past their end."""

    points: np.ndarray  # [R, P, 2]
    normals: np.ndarray  # [R, P, 2] unit left normals
    curvature: np.ndarray  # [R, P] signed, 1/m
    speed_limit: np.ndarray  # [R, P] m/s: curve speed limit with a braking envelope ahead of curves
    length: np.ndarray  # [R] m, without the continuation
    stop_s: np.ndarray  # [R] arc length of the stop line, inf without a signal
    arm: np.ndarray  # [R] signal group, -1 without a signal
    spawn: np.ndarray  # [R, 2, 2] two (start, end) arc-length intervals (empty ones have start == end)
    segments: np.ndarray  # [R, 3] segment ids along the route (-1 padding)
    segment_starts: np.ndarray  # [R, 3] arc length where they begin (inf padding)
    segment_at: np.ndarray  # [R, G] arc length where segment g begins on route r, -inf if not on it
    first_route: np.ndarray  # [M] index of layout m's first route
    num_routes: np.ndarray  # [M]

    @classmethod
    def build(cls, layouts: list[Layout]) -> RouteTable:
        routes = [r for lay in layouts for r in lay.routes]
        ext = int(ROUTE_EXTENSION / ROUTE_STEP)
        size = max(len(r) for r in routes) + ext
        points = np.zeros((len(routes), size, 2))
        for j, r in enumerate(routes):
            direction = (r[-1] - r[-2]) / np.linalg.norm(r[-1] - r[-2])
            extra = r[-1] + ROUTE_STEP * np.arange(1, size - len(r) + 1)[:, None] * direction
            points[j] = np.concatenate([r, extra])
        tangent = np.gradient(points, axis=1)
        tangent /= np.linalg.norm(tangent, axis=2, keepdims=True)
        normals = np.stack([-tangent[..., 1], tangent[..., 0]], axis=2)
        heading = np.unwrap(np.arctan2(tangent[..., 1], tangent[..., 0]), axis=1)
        curvature = np.gradient(heading, axis=1) / ROUTE_STEP
        # v_lim(s)^2 = min over s' >= s of (v_curve(s')^2 + 2 b (s' - s)): a reverse running minimum.
        bend = np.maximum.reduce([np.abs(np.roll(curvature, k, axis=1)) for k in (-2, -1, 0, 1, 2)])
        v_curve_sq = np.minimum(LATERAL_ACCEL / np.maximum(bend, 1e-6), 40.0**2)
        s = ROUTE_STEP * np.arange(size)
        envelope = np.minimum.accumulate((v_curve_sq + 2 * CURVE_BRAKING * s)[:, ::-1], axis=1)[:, ::-1]
        speed_limit = np.sqrt(np.maximum(envelope - 2 * CURVE_BRAKING * s, 0.0))

        seg_lists = [seg for lay in layouts for seg in lay.segments]
        start_lists = [st for lay in layouts for st in lay.segment_starts]
        segments = np.full((len(routes), 3), -1, np.int64)
        starts = np.full((len(routes), 3), np.inf)
        num_segments = max(max(seg) for seg in seg_lists) + 1
        segment_at = np.full((len(routes), num_segments), -np.inf)
        for j, (seg, st) in enumerate(zip(seg_lists, start_lists, strict=True)):
            segments[j, : len(seg)] = seg
            starts[j, : len(st)] = st
            segment_at[j, seg] = st
        spawn = np.zeros((len(routes), 2, 2))
        for j, intervals in enumerate(iv for lay in layouts for iv in lay.spawn):
            spawn[j, : len(intervals)] = intervals
        counts = np.array([len(lay.routes) for lay in layouts])
        return cls(
            points=points,
            normals=normals,
            curvature=curvature,
            speed_limit=speed_limit,
            length=np.array([_length(r) for r in routes]),
            stop_s=np.array([s for lay in layouts for s in lay.stop_s]),
            arm=np.array([a for lay in layouts for a in lay.arm]),
            spawn=spawn,
            segments=segments,
            segment_starts=starts,
            segment_at=segment_at,
            first_route=np.concatenate([[0], np.cumsum(counts)[:-1]]),
            num_routes=counts,
        )

    def at(self, route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point [..., 2], left normal [..., 2] and curvature [...] at arc length s (nearest route point)."""
        idx = np.clip(np.rint(s / ROUTE_STEP).astype(np.int64), 0, self.points.shape[1] - 1)
        return self.points[route, idx], self.normals[route, idx], self.curvature[route, idx]


# ----------------------------------------------------------------------------------------------------
# Vehicles: spawning and the controller
# ----------------------------------------------------------------------------------------------------


@dataclass
class Fleet:
    """Vehicles of S scenes padded to V slots (valid ones first), with their fixed driver parameters."""

    valid: np.ndarray  # [S, V] bool
    route: np.ndarray  # [S, V] global route index
    s0: np.ndarray  # [S, V] starting arc length
    offset: np.ndarray  # [S, V] m, the driver's mean lateral offset from the lane centre (left positive)
    weave_amp: np.ndarray  # [S, V] m, amplitude of a slow weave around that offset
    weave_period: np.ndarray  # [S, V] s
    weave_phase: np.ndarray  # [S, V] rad
    stopped: np.ndarray  # [S, V] bool, speed target 0
    v_base: np.ndarray  # [S, V] m/s, mean speed target
    v_amp: np.ndarray  # [S, V] relative amplitude of the slow speed-target variation
    v_period: np.ndarray  # [S, V] s
    v_phase: np.ndarray  # [S, V] rad
    a_max: np.ndarray  # [S, V] m/s^2, IDM acceleration
    b_comf: np.ndarray  # [S, V] m/s^2, IDM comfortable deceleration
    headway: np.ndarray  # [S, V] s, IDM time headway
    min_gap: np.ndarray  # [S, V] m, IDM standstill bumper gap
    green: np.ndarray  # [S] s, signal green time per arm
    signal_offset: np.ndarray  # [S] s, signal cycle phase at t = 0

    def take(self, scenes: np.ndarray) -> Fleet:
        """The fleet of some scenes, with slots trimmed to their largest vehicle count."""
        slots = max(int(self.valid[scenes].sum(1).max()), 1)
        return Fleet(
            **{
                name: value[scenes, :slots] if value.ndim == 2 else value[scenes]
                for name, value in vars(self).items()
            }
        )


def speed_target(fleet: Fleet, t: float) -> np.ndarray:
    """[S, V] m/s: the slowly varying desired speed (0 for stopped vehicles), before curve limits."""
    wave = 1.0 + fleet.v_amp * np.sin(2 * math.pi * t / fleet.v_period + fleet.v_phase)
    return np.where(fleet.stopped, 0.0, fleet.v_base * wave)


def lateral_offset(fleet: Fleet, t: float) -> np.ndarray:
    """[S, V] m: where in its lane the driver aims (left positive), weaving slowly around its mean."""
    return fleet.offset + fleet.weave_amp * np.sin(2 * math.pi * t / fleet.weave_period + fleet.weave_phase)


def green_light(fleet: Fleet, arm: np.ndarray, t: float) -> np.ndarray:
    """[S, V] bool: the vehicle's signal group has green at time t (one arm at a time, then all red)."""
    slot = fleet.green + SIGNAL_ALL_RED
    phase = np.mod(t + fleet.signal_offset, 4 * slot)
    active = np.floor(phase / slot)
    lit = (phase - active * slot) < fleet.green
    return (arm == active[:, None]) & lit[:, None]


def spawn(
    table: RouteTable,
    scene_layout: np.ndarray,
    focus: np.ndarray,
    counts: np.ndarray,
    horizon: float,
    rng: np.random.Generator,
) -> Fleet:
    """Place counts[s] vehicles per scene on random routes of its layout, >= SPAWN_GAP m from each other and
    within SPAWN_RADIUS m of the scene's focus point [S, 2].

    Each slot is sampled up to SPAWN_TRIES times (vectorised over scenes); a moving vehicle starts far enough
    from its route's end to drive `horizon` seconds at its highest speed target.
    """
    num_scenes, slots = len(counts), int(counts.max())
    shape = (num_scenes, slots)
    lo_v, hi_v = SPEED_RANGE
    amp = rng.uniform(0.0, 0.15, shape)
    fleet = Fleet(
        valid=np.zeros(shape, bool),
        route=np.zeros(shape, np.int64),
        s0=np.zeros(shape),
        offset=np.clip(rng.normal(0.0, 0.15, shape), -0.3, 0.3),
        weave_amp=rng.uniform(0.0, 0.2, shape),
        weave_period=rng.uniform(4.0, 12.0, shape),
        weave_phase=rng.uniform(0.0, 2 * math.pi, shape),
        stopped=np.zeros(shape, bool),
        v_base=np.zeros(shape),
        v_amp=amp,
        v_period=rng.uniform(6.0, 20.0, shape),
        v_phase=rng.uniform(0.0, 2 * math.pi, shape),
        a_max=rng.uniform(1.0, 2.0, shape),
        b_comf=rng.uniform(1.5, 3.0, shape),
        headway=rng.uniform(1.0, 1.8, shape),
        min_gap=rng.uniform(2.0, 3.0, shape),
        green=rng.uniform(*SIGNAL_GREEN, num_scenes),
        signal_offset=rng.uniform(0.0, 4 * (SIGNAL_GREEN[1] + SIGNAL_ALL_RED), num_scenes),
    )
    position = np.full((num_scenes, slots, 2), 1e9)
    for v in range(slots):
        for _ in range(SPAWN_TRIES):
            todo = (counts > v) & ~fleet.valid[:, v]
            if not todo.any():
                break
            route = table.first_route[scene_layout] + rng.integers(0, table.num_routes[scene_layout])
            stopped = rng.random(num_scenes) < STOPPED_SHARE
            v_base = rng.uniform(lo_v / (1 - amp[:, v]), hi_v / (1 + amp[:, v]))
            travel = np.where(stopped, 0.0, v_base * (1 + amp[:, v]) * horizon) + END_MARGIN
            start, end = table.spawn[route, :, 0], table.spawn[route, :, 1]  # [S, 2]
            end = np.minimum(end, (table.length[route] - travel)[:, None])
            room = np.maximum(end - start, 0.0)
            pick = rng.random(num_scenes) * room.sum(1)
            first = pick < room[:, 0]
            s0 = np.where(first, start[:, 0] + pick, start[:, 1] + pick - room[:, 0])
            point, normal, _ = table.at(route, s0)
            point = point + lateral_offset(fleet, 0.0)[:, v, None] * normal
            clear = (np.linalg.norm(position[:, :v] - point[:, None], axis=2) >= SPAWN_GAP).all(1)
            near = np.linalg.norm(focus - point, axis=1) <= SPAWN_RADIUS
            ok = todo & (room.sum(1) > 0) & clear & near
            fleet.valid[ok, v] = True
            fleet.route[ok, v] = route[ok]
            fleet.s0[ok, v] = s0[ok]
            fleet.stopped[ok, v] = stopped[ok]
            fleet.v_base[ok, v] = v_base[ok]
            position[ok, v] = point[ok]
    order = np.argsort(~fleet.valid, axis=1, kind="stable")  # valid vehicles first
    for name, value in vars(fleet).items():
        if isinstance(value, np.ndarray) and value.shape == shape:
            setattr(fleet, name, np.take_along_axis(value, order, axis=1))
    return fleet


@dataclass
class State:
    """Vehicle states [S, V] plus what the controller carries from step to step."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    s: np.ndarray  # arc length along the route
    index: np.ndarray  # nearest route point
    kappa: np.ndarray  # last applied curvature
    committed: np.ndarray  # bool: too close to stop when its light turned red, so it goes on


def leader_gaps(table: RouteTable, fleet: Fleet, state: State, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Bumper gap [S, V] to what the vehicle must follow and that obstacle's speed along its heading.

    Candidates: vehicles ahead on the lane segments of its own route (exact along curves and through shared
    lanes), anything within CONE_RANGE m in its path (path bent by its current curvature; catches junction
    conflicts and diverging routes), and the stop line while its light is red.
    """
    seg_k = (table.segment_starts[fleet.route, 1:] <= state.s[..., None]).sum(-1)  # [S, V]
    segment = np.take_along_axis(table.segments[fleet.route], seg_k[..., None], axis=2)[..., 0]
    sigma = state.s - np.take_along_axis(table.segment_starts[fleet.route], seg_k[..., None], axis=2)[..., 0]
    # Arc length of vehicle j on vehicle i's route, -inf where j's lane is not on it: [S, Vi, Vj].
    s_on_route = table.segment_at[fleet.route[:, :, None], segment[:, None, :]] + sigma[:, None, :]
    ahead = s_on_route - state.s[:, :, None]
    pair = fleet.valid[:, :, None] & fleet.valid[:, None, :] & ~np.eye(fleet.valid.shape[1], dtype=bool)
    along = np.where(pair & (ahead > 0), ahead, np.inf)

    cos, sin = np.cos(state.heading), np.sin(state.heading)
    dx = state.x[:, None, :] - state.x[:, :, None]
    dy = state.y[:, None, :] - state.y[:, :, None]
    fwd = cos[..., None] * dx + sin[..., None] * dy
    lat = -sin[..., None] * dx + cos[..., None] * dy - 0.5 * state.kappa[..., None] * fwd**2
    in_path = pair & (fwd > 0.1) & (fwd < CONE_RANGE) & (np.abs(lat) < CONE_HALF_WIDTH)
    centre_gap = np.minimum(along, np.where(in_path, fwd, np.inf))

    lead = np.argmin(centre_gap, axis=2)
    gap = np.take_along_axis(centre_gap, lead[..., None], axis=2)[..., 0] - VEHICLE_LENGTH
    lead_heading = np.take_along_axis(state.heading, lead, axis=1)
    lead_speed = np.take_along_axis(state.speed, lead, axis=1) * np.cos(lead_heading - state.heading)

    arm = table.arm[fleet.route]
    stop_gap = table.stop_s[fleet.route] - state.s - VEHICLE_LENGTH / 2
    red = (arm >= 0) & ~green_light(fleet, arm, t) & (stop_gap > -1.0) & ~state.committed
    use_stop = red & (stop_gap < gap)
    return np.where(use_stop, stop_gap, gap), np.where(use_stop, 0.0, lead_speed)


def controls(
    table: RouteTable, fleet: Fleet, state: State, t: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and curvature [S, V] within the bounds: IDM car following and pure-pursuit steering.

    Desired speed = the driver's speed target capped by the route's curve speed limit; the IDM term slows
    down behind leaders and for red lights. Pure pursuit aims at the route point max(5 m, 1 s * v) ahead
    (shifted by the driver's weaving lateral offset); curvature changes at most CURVATURE_RATE per step.
    """
    desired = np.minimum(speed_target(fleet, t), table.speed_limit[fleet.route, state.index])
    v = state.speed
    free = np.where(desired > 0.1, 1.0 - (v / np.maximum(desired, 0.1)) ** 4, -1.0)
    gap, lead_speed = leader_gaps(table, fleet, state, t)
    wanted_gap = fleet.min_gap + np.maximum(
        v * fleet.headway + v * (v - lead_speed) / (2 * np.sqrt(fleet.a_max * fleet.b_comf)), 0.0
    )
    accel = fleet.a_max * (free - (wanted_gap / np.maximum(gap, 0.1)) ** 2)
    accel = np.clip(accel, *ACCEL_BOUNDS)
    accel = np.maximum(accel, -v / dt)  # stop exactly at 0, never reverse

    lookahead = np.maximum(LOOKAHEAD_MIN, LOOKAHEAD_TIME * v)
    target_idx = np.minimum(
        state.index + np.ceil(lookahead / ROUTE_STEP).astype(np.int64), table.points.shape[1] - 1
    )
    shift = lateral_offset(fleet, t)[..., None] * table.normals[fleet.route, target_idx]
    target = table.points[fleet.route, target_idx] + shift
    dx, dy = target[..., 0] - state.x, target[..., 1] - state.y
    lateral = -np.sin(state.heading) * dx + np.cos(state.heading) * dy
    pursuit = 2.0 * lateral / np.maximum(dx**2 + dy**2, 1e-6)
    kappa = state.kappa + np.clip(pursuit - state.kappa, -CURVATURE_RATE, CURVATURE_RATE)
    kappa = np.clip(kappa, -CURVATURE_BOUND, CURVATURE_BOUND)
    return accel, kappa


def _track(table: RouteTable, fleet: Fleet, state: State, advance: np.ndarray) -> None:
    """Update the arc length along the route after a move of `advance` metres: predict, then project the
    position onto the route twice (points are ROUTE_STEP apart, so this is exact to millimetres)."""
    s = state.s + advance
    last = table.points.shape[1] - 1
    for _ in range(2):
        index = np.clip(np.rint(s / ROUTE_STEP).astype(np.int64), 0, last)
        point = table.points[fleet.route, index]
        normal = table.normals[fleet.route, index]
        along = normal[..., 1] * (state.x - point[..., 0]) - normal[..., 0] * (state.y - point[..., 1])
        s = index * ROUTE_STEP + along
    state.s = s
    state.index = np.clip(np.rint(s / ROUTE_STEP).astype(np.int64), 0, last)


# ----------------------------------------------------------------------------------------------------
# Simulation loop
# ----------------------------------------------------------------------------------------------------


def initial_state(table: RouteTable, fleet: Fleet) -> State:
    """Vehicles on their routes at s0, aligned with the lane, at a speed they can stop from behind their
    leader (or red light) with 3 m/s^2; stopped vehicles stand."""
    point, normal, kappa = table.at(fleet.route, fleet.s0)
    point = point + lateral_offset(fleet, 0.0)[..., None] * normal
    zeros = np.zeros(fleet.valid.shape)
    state = State(
        x=np.where(fleet.valid, point[..., 0], 1e9 + np.arange(zeros.shape[1]) * 100.0),
        y=np.where(fleet.valid, point[..., 1], 1e9),
        heading=np.arctan2(-normal[..., 0], normal[..., 1]),
        speed=zeros.copy(),
        s=fleet.s0.copy(),
        index=np.rint(fleet.s0 / ROUTE_STEP).astype(np.int64),
        kappa=np.where(fleet.valid, np.clip(kappa, -CURVATURE_BOUND, CURVATURE_BOUND), 0.0),
        committed=np.zeros(fleet.valid.shape, bool),
    )
    _track(table, fleet, state, np.zeros_like(state.s))
    desired = np.minimum(speed_target(fleet, 0.0), table.speed_limit[fleet.route, state.index])
    gap, _ = leader_gaps(table, fleet, state, 0.0)
    safe = np.sqrt(2 * 3.0 * np.maximum(gap - fleet.min_gap, 0.0))
    state.speed = np.where(fleet.valid & ~fleet.stopped, np.minimum(desired, safe), 0.0)
    return state


def simulate(table: RouteTable, fleet: Fleet, warmup: int, num_dense: int, dt: float) -> np.ndarray:
    """Run warmup + num_dense steps; return the dense record [S, V, num_dense, 6] of the last num_dense.

    Row j = (x, y, heading, speed, acceleration, curvature): the state at step j and the controls applied
    from it, so rolling the bicycle model from row 0 with the recorded controls reproduces every row.
    """
    state = initial_state(table, fleet)
    arm = table.arm[fleet.route]
    dense = np.zeros((*fleet.valid.shape, num_dense, 6))
    was_green = green_light(fleet, arm, -dt)
    for step in range(warmup + num_dense):
        t = step * dt
        green = green_light(fleet, arm, t)
        # When a light turns red, vehicles that cannot stop before the line with 3 m/s^2 drive on.
        stop_gap = table.stop_s[fleet.route] - state.s - VEHICLE_LENGTH / 2
        turned_red = (arm >= 0) & was_green & ~green
        state.committed = np.where(
            turned_red, (stop_gap > -1.0) & (stop_gap < state.speed**2 / 6.0), state.committed & ~green
        )
        was_green = green
        accel, kappa = controls(table, fleet, state, t, dt)
        if step >= warmup:
            dense[:, :, step - warmup] = np.stack(
                [state.x, state.y, state.heading, state.speed, accel, kappa], -1
            )
        v, heading = state.speed, state.heading
        state.x = state.x + v * np.cos(heading) * dt
        state.y = state.y + v * np.sin(heading) * dt
        state.heading = heading + v * kappa * dt
        state.speed = np.maximum(v + accel * dt, 0.0)
        state.kappa = kappa
        _track(table, fleet, state, v * dt)
    return dense


# ----------------------------------------------------------------------------------------------------
# Sampling into records
# ----------------------------------------------------------------------------------------------------


def layout_kind(scene_name: str) -> str:
    """The layout kind a generated scene's name carries ("synth-intersection-0042" -> "intersection")."""
    for kind in LAYOUT_KINDS:
        if f"-{kind}-" in scene_name:
            return kind
    raise ValueError(f"{scene_name!r} is not a generated scene name (no kind from {LAYOUT_KINDS})")


def sampling_factor(dt: float, sim_dt: float) -> int:
    """Simulation steps per recorded frame; dt must be a whole multiple of sim_dt."""
    factor = round(dt / sim_dt) if sim_dt > 0 else 0
    if factor < 1 or abs(factor * sim_dt - dt) > 1e-9:
        raise DataError(f"data.dt={dt} must be a positive whole multiple of data.sim_dt={sim_dt}")
    return factor


def dense_hist_steps(hist_len: int, dt: float, sim_dt: float) -> int:
    """Dense samples up to and including the current frame (DenseStates.hist_steps)."""
    return (hist_len - 1) * sampling_factor(dt, sim_dt) + 1


def to_records(
    dense: np.ndarray,
    fleet: Fleet,
    scenes: np.ndarray,
    scene_layout: np.ndarray,
    kinds: list[str],
    hist_len: int,
    factor: int,
    obs_noise_std: float,
    scene_prefix: str,
    rng: np.random.Generator,
) -> list[Record]:
    """Records of `scenes` from their dense states [S, V, J, 6] (modified in place): 2 Hz positions,
    headings, scored agents.

    Scored (pred_mask): most moving vehicles, few stopped ones, at least one per scene (the one that moved
    most if the draw picked none). Dense headings are shifted by a multiple of 2 pi so the current frame's
    lies in (-pi, pi] like the 2 Hz headings; within a record they stay continuous.
    """
    frames = dense[:, :, ::factor]  # [S, V, H + T, 6]
    positions = frames[..., :2] + rng.normal(0.0, 1.0, frames[..., :2].shape) * obs_noise_std
    current = (hist_len - 1) * factor
    heading = np.angle(np.exp(1j * frames[:, :, :hist_len, 2]))
    turns = np.round(dense[:, :, current, 2] / (2 * math.pi))
    dense[..., 2] -= 2 * math.pi * turns[..., None]
    travelled = np.linalg.norm(dense[:, :, -1, :2] - dense[:, :, 0, :2], axis=-1)
    moving = (travelled > 2.0) | (dense[:, :, current, 3] > 0.5)
    scored = fleet.valid & (
        rng.random(moving.shape) < np.where(moving, SCORED_SHARE_MOVING, SCORED_SHARE_STOPPED)
    )
    most = np.argmax(np.where(fleet.valid, travelled, -1.0), axis=1)
    none = ~scored.any(1)
    scored[none, most[none]] = True
    counts = fleet.valid.sum(1)
    records = []
    for i, (scene, n) in enumerate(zip(scenes, counts, strict=True)):
        records.append(
            Record(
                hist=positions[i, :n, :hist_len],
                hist_mask=np.ones((n, hist_len), bool),
                fut=positions[i, :n, hist_len:],
                fut_mask=np.ones((n, positions.shape[2] - hist_len), bool),
                pred_mask=scored[i, :n],
                heading=heading[i, :n],
                agent_type=np.full(n, VEHICLE, np.int64),
                agent_id=np.arange(n, dtype=np.int64),
                scene_name=f"{scene_prefix}-{kinds[scene_layout[scene]]}-{scene:04d}",
                frame=hist_len - 1,
                map_index=int(scene_layout[scene]),
                dense=dense[i, :n],
            )
        )
    return records


def generate(
    num_scenes: int,
    seed: int,
    hist_len: int = 4,
    fut_len: int = 12,
    dt: float = 0.5,
    sim_dt: float = 0.1,
    num_layouts: int = 32,
    min_agents: int = 2,
    max_agents: int = 15,
    scene_prefix: str = "synth",
    obs_noise_std: float = 0.0,
) -> tuple[list[Record], MapStore]:
    """`num_scenes` records (world coordinates, one per scene) and the rasters of the layouts they use.

    Deterministic by seed. Scene i uses layout `record.map_index`; its name says the layout kind, e.g.
    "synth-intersection-0042". obs_noise_std (m) adds Gaussian noise to the 2 Hz positions only.
    """
    if num_scenes < 1:
        raise DataError(f"data.num_scenes must be >= 1, got {num_scenes}")
    if hist_len < 1 or fut_len < 1:
        raise DataError(f"data.hist_len and data.fut_len must be >= 1, got {hist_len}, {fut_len}")
    if num_layouts < 1:
        raise DataError(f"data.num_layouts must be >= 1, got {num_layouts}")
    if not 1 <= min_agents <= max_agents:
        raise DataError(f"need 1 <= data.min_agents <= data.max_agents, got {min_agents}, {max_agents}")
    if obs_noise_std < 0:
        raise DataError(f"data.obs_noise_std must be >= 0, got {obs_noise_std}")
    factor = sampling_factor(dt, sim_dt)
    rng = np.random.default_rng(seed)
    layouts = make_layouts(num_layouts, rng)
    rasters = [rasterize(layout) for layout in layouts]
    table = RouteTable.build(layouts)

    scene_layout = rng.integers(0, num_layouts, num_scenes)
    counts = rng.integers(min_agents, max_agents + 1, num_scenes)
    num_dense = (hist_len - 1 + fut_len) * factor + 1
    warmup = round(WARMUP_S / sim_dt)
    angle, radius = rng.uniform(0, 2 * math.pi, num_scenes), FOCUS_SPREAD * np.sqrt(rng.random(num_scenes))
    focus = np.stack([layout.center for layout in layouts])[scene_layout]
    focus = focus + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    fleet = spawn(table, scene_layout, focus, counts, (warmup + num_dense) * sim_dt, rng)
    placed = fleet.valid.sum(1)
    if (placed < min_agents).any():
        worst = int(np.argmin(placed))
        raise DataError(
            f"scene {worst} fits only {placed[worst]} vehicles (data.min_agents={min_agents}); lower it"
        )
    kinds = [layout.kind for layout in layouts]
    by_scene: dict[int, Record] = {}
    # Chunks of scenes with similar vehicle counts: less padding in the [S, V, V] pair terms.
    by_count = np.argsort(placed, kind="stable")
    for scenes in np.array_split(by_count, -(-num_scenes // SIM_CHUNK)):
        part = fleet.take(scenes)
        dense = simulate(table, part, warmup, num_dense, sim_dt)
        chunk = to_records(
            dense, part, scenes, scene_layout, kinds, hist_len, factor, obs_noise_std, scene_prefix, rng
        )
        by_scene.update(zip(scenes.tolist(), chunk, strict=True))
    maps = MapStore(
        images=[image for image, _ in rasters], corner=np.stack([c for _, c in rasters]), scale=MAP_SCALE
    )
    return [by_scene[i] for i in range(num_scenes)], maps


class SyntheticSource:
    """DataModule source for the generator: each split is its own `generate` call (own seed, own layouts)."""

    name = "synthetic"

    def __init__(
        self,
        num_scenes: dict[str, int],
        seed: int = 0,
        hist_len: int = 4,
        fut_len: int = 12,
        dt: float = 0.5,
        sim_dt: float = 0.1,
        num_layouts: int = 32,
        min_agents: int = 2,
        max_agents: int = 15,
        obs_noise_std: float = 0.0,
        use_maps: bool = True,
    ) -> None:
        missing = [s for s in SPLITS if s not in num_scenes]
        if missing:
            raise DataError(f"data.source.num_scenes lacks {missing}; give a scene count per split")
        self.num_scenes = {s: int(num_scenes[s]) for s in SPLITS}
        self.seed = seed
        self.hist_len, self.fut_len, self.dt, self.sim_dt = hist_len, fut_len, dt, sim_dt
        self.num_layouts, self.min_agents, self.max_agents = num_layouts, min_agents, max_agents
        self.obs_noise_std = obs_noise_std
        self.use_maps = use_maps
        sampling_factor(dt, sim_dt)

    def files(self, split: str) -> list[Path]:
        """No files: the cache key is the config (and this module's code)."""
        return []

    def config(self) -> dict:
        return dict(vars(self))

    def dense_info(self) -> dict:
        return {
            "dense_dt": self.sim_dt,
            "dense_hist_steps": dense_hist_steps(self.hist_len, self.dt, self.sim_dt),
        }

    def load(self, split: str) -> tuple[list[Record], MapStore | None]:
        records, maps = generate(
            self.num_scenes[split],
            seed=self.seed * len(SPLITS) + SPLITS.index(split),
            hist_len=self.hist_len,
            fut_len=self.fut_len,
            dt=self.dt,
            sim_dt=self.sim_dt,
            num_layouts=self.num_layouts,
            min_agents=self.min_agents,
            max_agents=self.max_agents,
            scene_prefix=f"synth-{split}",
            obs_noise_std=self.obs_noise_std,
        )
        return records, (maps if self.use_maps else None)
