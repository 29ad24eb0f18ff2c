"""The ego's route: a lane-centre path derived from its logged track and the drivable raster.

The shared labels have no lane graph, so the route is built from what the log says the ego did: its
logged positions (history and future), resampled every `spacing` metres along their arc length,
smoothed, and extended straight ahead beyond the last logged point (plans may outrun the log). Where the
raster shows the lane's edges on both sides within `search` metres (a divider, or the end of the
drivable area), the path is moved to the middle between them by at most `max_shift` metres: the logged
ego drives near, not exactly on, its lane centre. The route's geometry stands for the route a navigation
system gives the ego; the logged arc position of every frame (`progress`) is kept for the record and for
tests, and left out of what the planners see (`Route.geometry()`): their speed comes from a target speed
and the predictions, never from how fast the logged driver went.

Frenet coordinates: arc position s along the route (metres from its first point) and signed lateral
offset d (positive to the left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from data.batch import RasterMap
from planning.geometry import lane_boundary, path_headings

LANE_WIDTH_MAX = 6.0  # m; edges found farther apart belong to a wider area (junction), no shift


@dataclass(frozen=True)
class Route:
    """B routes sampled every `spacing` metres (module docstring)."""

    points: Tensor  # [B, S, 2] scene frame
    heading: Tensor  # [B, S] radians, unwrapped along the route
    spacing: float  # metres between samples
    progress: Tensor | None  # [B, F] arc position of the logged ego at every frame; None for planners

    def geometry(self) -> Route:
        """The route without the logged progress: what a planner may see."""
        return Route(points=self.points, heading=self.heading, spacing=self.spacing, progress=None)

    def at(self, s: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        """Scene-frame positions [B, ..., 2] and route headings [B, ...] of Frenet (s, d) [B, ...]
        (linear between samples, extrapolated straight beyond the ends)."""
        b, count = self.points.shape[:2]
        idx = s.reshape(b, -1) / self.spacing
        i0 = idx.floor().clamp(0, count - 2)
        w = (idx - i0)[..., None]
        i0 = i0.long()
        p0, p1 = _gather(self.points, i0), _gather(self.points, i0 + 1)
        h0 = torch.gather(self.heading, 1, i0)
        h1 = torch.gather(self.heading, 1, i0 + 1)
        heading = h0 + w[..., 0].clamp(0, 1) * (h1 - h0)
        normal = torch.stack([-torch.sin(heading), torch.cos(heading)], -1)
        xy = p0 + w * (p1 - p0) + d.reshape(b, -1)[..., None] * normal
        return xy.reshape(*s.shape, 2), heading.reshape(s.shape)

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Frenet (s, d) [B, ...] of scene-frame points [B, ..., 2] (nearest sample, then its tangent)."""
        b = points.shape[0]
        flat = points.reshape(b, -1, 2)
        nearest = torch.cdist(flat, self.points).argmin(-1)  # [B, M]
        rel = flat - _gather(self.points, nearest)
        h = torch.gather(self.heading, 1, nearest)
        along = rel[..., 0] * torch.cos(h) + rel[..., 1] * torch.sin(h)
        side = -rel[..., 0] * torch.sin(h) + rel[..., 1] * torch.cos(h)
        s = nearest.to(points.dtype) * self.spacing + along
        return s.reshape(points.shape[:-1]), side.reshape(points.shape[:-1])

    def logged(self, frames: Tensor) -> Tensor:
        """The logged arc position [B, ...] at fractional frame indices `frames` [B, ...] of the track;
        after its last frame the log is continued at its final speed."""
        if self.progress is None:
            raise ValueError("this route carries no logged progress (planners see the geometry only)")
        b, f = self.progress.shape
        x = frames.reshape(b, -1)
        i0 = x.floor().clamp(0, f - 2)
        w = x - i0
        i0 = i0.long()
        s0 = torch.gather(self.progress, 1, i0)
        s1 = torch.gather(self.progress, 1, i0 + 1)
        return (s0 + w * (s1 - s0)).reshape(frames.shape)


def _gather(x: Tensor, idx: Tensor) -> Tensor:
    """x [B, S, C] at indices idx [B, M] -> [B, M, C]."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


def _smooth(x: Tensor, window: int) -> Tensor:
    """Moving average along dim 1 of x [B, S, C] (edge values repeated)."""
    if window <= 1:
        return x
    pad = window // 2
    y = F.pad(x.transpose(1, 2), (pad, window - 1 - pad), mode="replicate")
    kernel = torch.ones(x.shape[-1], 1, window, dtype=x.dtype, device=x.device) / window
    return F.conv1d(y, kernel, groups=x.shape[-1]).transpose(1, 2)


def _headings(points: Tensor) -> Tensor:
    """Unwrapped tangent directions [B, S] of sampled paths [B, S, 2] (central differences)."""
    d = torch.cat(
        [points[:, 1:2] - points[:, :1], points[:, 2:] - points[:, :-2], points[:, -1:] - points[:, -2:-1]], 1
    )
    raw = torch.atan2(d[..., 1], d[..., 0])
    step = torch.remainder(torch.diff(raw, dim=1) + math.pi, 2 * math.pi) - math.pi
    return torch.cat([raw[:, :1], raw[:, :1] + torch.cumsum(step, 1)], 1)


def build_route(
    track: Tensor,
    start_heading: Tensor,
    maps: RasterMap | None,
    spacing: float = 0.5,
    extension: float = 100.0,
    smooth: float = 5.0,
    lane_centre: bool = True,
    search: float = 4.0,
    max_shift: float = 1.0,
) -> Route:
    """Routes of logged ego tracks [B, F, 2] (every frame observed) with heading `start_heading` [B] at
    their first frame; `maps` gives the lane-centre correction (module docstring)."""
    b, f, _ = track.shape
    end_heading = path_headings(track, start_heading)[:, -1]
    end = track[:, -1] + extension * torch.stack([torch.cos(end_heading), torch.sin(end_heading)], -1)
    poly = torch.cat([track, end[:, None]], 1)  # [B, F+1, 2]
    seg = (poly[:, 1:] - poly[:, :-1]).norm(dim=-1)
    arc = torch.cat([torch.zeros_like(seg[:, :1]), torch.cumsum(seg, 1)], 1)  # [B, F+1]
    count = int(math.ceil(float(arc[:, -1].max()) / spacing)) + 1
    grid = torch.arange(count, device=track.device, dtype=track.dtype) * spacing
    i = torch.searchsorted(arc.contiguous(), grid.expand(b, -1).contiguous(), right=True) - 1
    i = i.clamp(0, f - 1)
    a0 = torch.gather(arc, 1, i)
    length = torch.gather(seg, 1, i).clamp(min=1e-6)
    w = ((grid - a0) / length)[..., None]  # beyond the extension: straight on
    points = _gather(poly, i) + w * (_gather(poly, i + 1) - _gather(poly, i))
    points = _smooth(points, int(round(smooth / spacing)))
    heading = _headings(points)
    if lane_centre and maps is not None:
        offsets = torch.arange(-search, search + 1e-6, 0.2, device=track.device, dtype=track.dtype)
        normal = torch.stack([-torch.sin(heading), torch.cos(heading)], -1)  # [B, S, 2]
        probe = points[:, :, None] + offsets[:, None] * normal[:, :, None]  # [B, S, O, 2]
        edge = lane_boundary(maps, probe)  # [B, S, O]
        big = torch.full_like(probe[..., 0], float("inf"))
        left = torch.where(edge & (offsets > 0), offsets.expand_as(big), big).amin(-1)
        right = torch.where(edge & (offsets < 0), offsets.expand_as(big), -big).amax(-1)
        on_edge = edge[:, :, offsets.abs().argmin()]
        ok = torch.isfinite(left) & torch.isfinite(right) & (left - right < LANE_WIDTH_MAX) & ~on_edge
        shift = torch.where(ok, (left + right) / 2, torch.zeros_like(left)).clamp(-max_shift, max_shift)
        shift = _smooth(shift[..., None], int(round(2 * smooth / spacing)))[..., 0]
        points = points + shift[..., None] * normal
        heading = _headings(points)
    route = Route(points=points, heading=heading, spacing=spacing, progress=torch.zeros_like(track[..., 0]))
    s, _ = route.project(track)
    return Route(points=points, heading=heading, spacing=spacing, progress=s.cummax(1).values)
