"""Bounds on motion, in SI units: physical (vehicle dynamics) and dataset statistics (Zhang et al. 2022).

`PhysicalBounds` holds the hard control bounds that AdvDO projects onto (acceleration [-4, 2] m/s^2,
curvature +-0.2 1/m, the values the AdvDO authors enforce, from AdvSim) and soft limits on the integrated
states (speed, curvature rate, lateral acceleration) that only enter penalties.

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

from advdo.dynamics import MIN_SPEED, interpolate_missing, inverse
from data.batch import VEHICLE, SceneBatch


@dataclass(frozen=True)
class PhysicalBounds:
    """Hard control bounds (projected) and soft state limits (penalised), SI units."""

    acc_min: float = -4.0  # m/s^2, hard
    acc_max: float = 2.0  # m/s^2, hard
    curvature_max: float = 0.2  # 1/m, hard, symmetric
    speed_max: float = 15.0  # m/s, soft (speed below 0, i.e. reversing, is penalised too)
    curvature_rate_max: float = 0.05  # 1/(m s), soft
    lateral_acc_max: float = 3.0  # m/s^2, soft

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
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(dataclasses.asdict(self), indent=2))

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

    This is `search_star`'s constraint: curvature (not heading change) and acceleration, estimated by
    finite differences at the data rate; only controls whose three defining points are observed count.
    """
    if positions.shape[-2] < 3:
        return torch.zeros(positions.shape[:-2], dtype=torch.bool, device=positions.device)
    _, controls = inverse(interpolate_missing(positions, mask), dt)
    valid = mask[..., :-2] & mask[..., 1:-1] & mask[..., 2:]  # [..., L-2]
    acc, curv = bounds.violations(controls[..., :-1, :], tol)
    return ((acc | curv) & valid).any(-1)
