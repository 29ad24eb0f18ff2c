"""Bounds on motion, in SI units: physical (vehicle dynamics) and dataset statistics (Zhang et al. 2022).

`PhysicalBounds` holds the hard bounds that every AdvDO trajectory satisfies and that the violation rate
judges (acceleration [-4, 2] m/s^2, curvature +-0.2 1/m, the values the AdvDO authors enforce, from
AdvSim; speed in [0, speed_max]: no reversing) and the limits of the optional soft terms (curvature rate,
lateral acceleration; `advdo.losses.l_dyn`). `project_controls` maps any controls onto the feasible set
of one anchored rollout: the box on (a, kappa), then the speed bounds, step by step from the anchor.

`DatasetBounds` are the `search` baseline's constraints: the largest |speed|, longitudinal / lateral
acceleration and jerk over all vehicle tracks of a training split, at the data rate (finite differences
of consecutive frames). They are computed from data (`DatasetBounds.from_batches`), cached as JSON
(`DatasetBounds.load_or_compute`) and never hard-coded. Zhang et al. quote theirs in metres per frame;
ours are in m/s, m/s^2, m/s^3 (multiply by dt, dt^2, dt^3 to compare).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from advdo.atomic import atomic_write_text
from advdo.dynamics import MIN_SPEED, interpolate_missing, inverse
from data.batch import VEHICLE, SceneBatch

# m/s (54 km/h): the AdvDO authors' speed bound; nuScenes val has a few faster vehicles (docs/eval.md),
# whose histories then count as infeasible
SPEED_MAX = 15.0


@dataclass(frozen=True)
class PhysicalBounds:
    """Hard bounds (projected, judged by the violation rate) and soft-term limits, SI units."""

    acc_min: float = -4.0  # m/s^2, hard
    acc_max: float = 2.0  # m/s^2, hard
    curvature_max: float = 0.2  # 1/m, hard, symmetric
    speed_max: float = SPEED_MAX  # m/s, hard; the lower speed bound is 0 (no reversing)
    curvature_rate_max: float = 0.05  # 1/(m s), soft term only
    lateral_acc_max: float = 3.0  # m/s^2, soft term only

    def __post_init__(self) -> None:
        if not self.acc_min < 0 < self.acc_max:
            raise ValueError(
                f"bounds.acc_min < 0 < bounds.acc_max required, got {self.acc_min}, {self.acc_max}"
            )
        for name in ("curvature_max", "speed_max", "curvature_rate_max", "lateral_acc_max"):
            if getattr(self, name) <= 0:
                raise ValueError(f"bounds.{name} must be positive, got {getattr(self, name)}")

    def lower(self, like: Tensor) -> Tensor:
        """[2] lower control bound (acceleration, curvature) on like's device and dtype."""
        return torch.tensor([self.acc_min, -self.curvature_max], device=like.device, dtype=like.dtype)

    def upper(self, like: Tensor) -> Tensor:
        return torch.tensor([self.acc_max, self.curvature_max], device=like.device, dtype=like.dtype)

    def project(self, controls: Tensor) -> Tensor:
        """Clamp controls [..., 2] onto the hard bounds."""
        return torch.maximum(torch.minimum(controls, self.upper(controls)), self.lower(controls))

    def project_controls(self, controls: Tensor, anchor_speed: Tensor, dt: float, backward: bool) -> Tensor:
        """Controls [..., L, 2] of a rollout anchored at speed anchor_speed [...] -> feasible controls.

        The box on (a, kappa) first; then, step by step away from the anchor (forward for Opt-init,
        backward for Opt-end), the speed is kept in [0, max(speed_max, previous speed)] by changing that
        step's acceleration only. The changed acceleration lies between the boxed one and 0, so it stays in
        the box; an anchor faster than speed_max may keep its speed but never gain. Identity on controls
        that are already feasible, so projecting twice changes nothing.
        """
        boxed = self.project(controls)
        acc = boxed[..., 0]
        if backward:  # backward in time is forward with the accelerations reversed and negated
            acc = -torch.flip(acc, (-1,))
        acc = self._project_speed(acc, anchor_speed.clamp(min=0.0), dt)
        if backward:
            acc = -torch.flip(acc, (-1,))
        return torch.stack([acc, boxed[..., 1]], -1)

    def _project_speed(self, acc: Tensor, v0: Tensor, dt: float) -> Tensor:
        """Forward speed projection of accelerations [..., L] from start speeds v0 >= 0 [...].

        The floor at 0 alone is the reflected walk w_t = S_t - min(0, min_{s <= t} S_s) of the unprojected
        speeds S (vectorised); rows where that walk also gains speed above speed_max are redone step by
        step (rare: only agents near the speed bound).
        """
        speed = torch.cat([v0[..., None], v0[..., None] + torch.cumsum(acc * dt, -1)], -1)  # [..., L+1]
        lift = -torch.cummin(speed, -1).values.clamp(max=0.0)  # non-decreasing, 0 until the floor binds
        floored = speed + lift
        gains_above = (floored[..., 1:] > self.speed_max) & (floored[..., 1:] > floored[..., :-1])
        fast = acc + torch.diff(lift, dim=-1) / dt  # exactly acc where the floor does not bind
        if not bool(gains_above.any()):
            return fast
        current, steps = v0, []
        for t in range(acc.shape[-1]):
            ceiling = torch.clamp(current, min=self.speed_max)
            nxt = torch.minimum(torch.clamp(current + acc[..., t] * dt, min=0.0), ceiling)
            steps.append((nxt - current) / dt)
            current = nxt
        return torch.where(gains_above.any(-1, keepdim=True), torch.stack(steps, -1), fast)

    def violations(self, controls: Tensor, tol: float = 1e-6) -> tuple[Tensor, Tensor]:
        """(acceleration, curvature) out of bounds per control step: two bool tensors [...]."""
        a, k = controls[..., 0], controls[..., 1]
        acc = (a < self.acc_min - tol) | (a > self.acc_max + tol)
        curv = k.abs() > self.curvature_max + tol
        return acc, curv


def track_kinematics(positions: Tensor, mask: Tensor, dt: float) -> dict[str, tuple[Tensor, Tensor]]:
    """Finite-difference kinematics of tracks [..., L, 2] (mask [..., L]) at the data rate.

    Returns name -> (value, valid) for speed [..., L-1], lon_acc / lat_acc [..., L-2], lon_jerk /
    lat_jerk [..., L-3] (SI units). Longitudinal is along the direction of motion (the mean of the two
    velocities around the acceleration; all of it counts as longitudinal when the agent stands still).
    """
    vel = (positions[..., 1:, :] - positions[..., :-1, :]) / dt
    v_ok = mask[..., 1:] & mask[..., :-1]
    speed = vel.norm(dim=-1)
    acc = (vel[..., 1:, :] - vel[..., :-1, :]) / dt
    a_ok = v_ok[..., 1:] & v_ok[..., :-1]
    direction = vel[..., 1:, :] + vel[..., :-1, :]
    norm = direction.norm(dim=-1, keepdim=True)
    moving = norm > 2 * MIN_SPEED
    unit = torch.where(moving, direction / norm.clamp(min=1e-9), torch.zeros_like(direction))

    def split(vec: Tensor, u: Tensor, still: Tensor) -> tuple[Tensor, Tensor]:
        lon = (vec * u).sum(-1)
        lat = vec[..., 0] * u[..., 1] - vec[..., 1] * u[..., 0]
        lon = torch.where(still, vec.norm(dim=-1), lon)
        return lon, torch.where(still, torch.zeros_like(lat), lat)

    lon_acc, lat_acc = split(acc, unit, ~moving[..., 0])
    jerk = (acc[..., 1:, :] - acc[..., :-1, :]) / dt
    j_ok = a_ok[..., 1:] & a_ok[..., :-1]
    lon_jerk, lat_jerk = split(jerk, unit[..., 1:, :], ~moving[..., 1:, 0])
    return {
        "speed": (speed, v_ok),
        "lon_acc": (lon_acc, a_ok),
        "lat_acc": (lat_acc, a_ok),
        "lon_jerk": (lon_jerk, j_ok),
        "lat_jerk": (lat_jerk, j_ok),
    }


def _tracks(batch: SceneBatch) -> tuple[Tensor, Tensor]:
    """Vehicle tracks hist ++ fut [B, N, H+T, 2] with their validity mask."""
    positions = torch.cat([batch.hist, batch.fut], dim=2)
    vehicle = batch.agent_mask & (batch.agent_type == VEHICLE)
    mask = torch.cat([batch.hist_mask, batch.fut_mask], dim=2) & vehicle[..., None]
    return positions, mask


@dataclass(frozen=True)
class DatasetBounds:
    """Largest |quantity| over the vehicle tracks of a split, SI units at the data rate dt."""

    speed: float
    lon_acc: float
    lat_acc: float
    lon_jerk: float
    lat_jerk: float
    dt: float
    num_tracks: int = 0
    source: str = ""

    QUANTITIES = ("speed", "lon_acc", "lat_acc", "lon_jerk", "lat_jerk")

    @classmethod
    def from_batches(cls, batches: Iterable[SceneBatch], source: str = "") -> DatasetBounds:
        maxima = dict.fromkeys(cls.QUANTITIES, 0.0)
        dt, tracks = None, 0
        for batch in batches:
            if dt is None:
                dt = batch.dt
            elif abs(batch.dt - dt) > 1e-9:
                raise ValueError(f"DatasetBounds: batches mix dt {dt} and {batch.dt}")
            positions, mask = _tracks(batch)
            tracks += int(mask.any(-1).sum())
            for name, (value, valid) in track_kinematics(positions, mask, batch.dt).items():
                if bool(valid.any()):
                    maxima[name] = max(maxima[name], float(value.abs()[valid].max()))
        if dt is None or tracks == 0:
            raise ValueError(
                f"DatasetBounds.from_batches: no vehicle tracks in {source or 'the given batches'}; the "
                "search attack's bounds are vehicle statistics (Zhang et al.), so a pedestrian-only "
                "dataset (ETH/UCY) cannot run attack=search: use search_star (physical bounds) instead"
            )
        return cls(**maxima, dt=dt, num_tracks=tracks, source=source)

    def save(self, path: str | Path) -> None:
        """Atomic: a process reading the cache never sees half a file."""
        atomic_write_text(path, json.dumps(dataclasses.asdict(self), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> DatasetBounds:
        return cls(**json.loads(Path(path).read_text()))

    @classmethod
    def load_or_compute(
        cls, path: str | Path, batches: Callable[[], Iterable[SceneBatch]], source: str = ""
    ) -> DatasetBounds:
        """Read the JSON cache at `path`, or compute from `batches()` and write it."""
        if Path(path).exists():
            return cls.load(path)
        bounds = cls.from_batches(batches(), source=source)
        bounds.save(path)
        return bounds

    def violated(self, positions: Tensor, mask: Tensor, dt: float, tol: float = 1e-6) -> Tensor:
        """Bool [...]: does any step of tracks [..., L, 2] exceed a bound."""
        if abs(dt - self.dt) > 1e-9:
            raise ValueError(f"DatasetBounds were computed at dt={self.dt}, data has dt={dt}")
        out = torch.zeros(positions.shape[:-2], dtype=torch.bool, device=positions.device)
        for name, (value, valid) in track_kinematics(positions, mask, dt).items():
            out |= ((value.abs() > getattr(self, name) + tol) & valid).any(-1)
        return out


def physical_violated(
    positions: Tensor, mask: Tensor, dt: float, bounds: PhysicalBounds, tol: float = 1e-6
) -> Tensor:
    """Bool [...]: do the data-rate controls (Phi^-1 of tracks [..., L, 2]) leave the hard bounds.

    This is `search_star`'s constraint: the hard bounds AdvDO is held to (acceleration, curvature, not
    heading change, and speed), estimated by finite differences at the data rate; only terms whose
    defining points are observed count (two for speed, three for the controls). A reversal shows as a
    heading flip of pi, i.e. a curvature far beyond the bound.
    """
    if positions.shape[-2] < 2:
        return torch.zeros(positions.shape[:-2], dtype=torch.bool, device=positions.device)
    states, controls = inverse(interpolate_missing(positions, mask), dt)
    speed_ok = mask[..., :-1] & mask[..., 1:]
    out = ((states[..., :-1, 3] > bounds.speed_max + tol) & speed_ok).any(-1)
    if positions.shape[-2] < 3:
        return out
    valid = mask[..., :-2] & mask[..., 1:-1] & mask[..., 2:]  # [..., L-2]
    acc, curv = bounds.violations(controls[..., :-1, :], tol)
    return out | ((acc | curv) & valid).any(-1)
