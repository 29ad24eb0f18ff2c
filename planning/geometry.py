"""Vehicle footprints: oriented boxes for counting collisions, discs for the planners' soft costs.

A footprint is a box of size (length, width) centred on the agent's position and turned to its heading.
Collisions are exact box overlaps (separating axes); the planners' costs use the usual cover of a box by
three discs along its length, whose clearance is smooth and cheap to take over many candidates.
"""

from __future__ import annotations

import torch
from torch import Tensor

from advdo.dynamics import wrap_angle
from data.batch import LANE_DIVIDER, ROAD_DIVIDER, RasterMap

CAR_SIZE = (4.6, 1.9)  # (length, width) in m when a box size is unknown: a typical passenger car
NUM_DISCS = 3
STILL_STEP = 0.2  # m per step; a shorter displacement leaves the heading undefined (held)


def box_corners(center: Tensor, heading: Tensor, size: Tensor) -> Tensor:
    """Corners [..., 4, 2] of boxes at center [..., 2], heading [...], size [..., 2] (length, width)."""
    fwd = torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # [..., 2]
    left = torch.stack([-fwd[..., 1], fwd[..., 0]], -1)
    signs = center.new_tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])  # [4, 2]
    half = size / 2
    return (
        center[..., None, :]
        + signs[:, 0, None] * (half[..., None, 0:1] * fwd[..., None, :])
        + signs[:, 1, None] * (half[..., None, 1:2] * left[..., None, :])
    )


def boxes_overlap(
    c1: Tensor, h1: Tensor, s1: Tensor, c2: Tensor, h2: Tensor, s2: Tensor, margin: float = 0.0
) -> Tensor:
    """Bool [...]: do two boxes (centres [..., 2], headings [...], sizes [..., 2]) overlap (broadcast).

    Separating-axis test over the two boxes' four edge directions; `margin` shrinks both boxes
    (a positive margin tolerates grazing contacts)."""
    h1, h2 = torch.broadcast_tensors(h1, h2)
    axes = torch.stack(
        [
            torch.stack([torch.cos(h1), torch.sin(h1)], -1),
            torch.stack([-torch.sin(h1), torch.cos(h1)], -1),
            torch.stack([torch.cos(h2), torch.sin(h2)], -1),
            torch.stack([-torch.sin(h2), torch.cos(h2)], -1),
        ],
        -2,
    )  # [..., 4, 2]

    def extent(h: Tensor, s: Tensor) -> Tensor:  # half-extent of a box projected on every axis
        fwd = torch.stack([torch.cos(h), torch.sin(h)], -1)[..., None, :]
        left = torch.stack([-torch.sin(h), torch.cos(h)], -1)[..., None, :]
        half = (s / 2 - margin).clamp(min=0)
        along = half[..., None, 0] * (axes * fwd).sum(-1).abs()
        return along + half[..., None, 1] * (axes * left).sum(-1).abs()

    gap = ((c2 - c1)[..., None, :] * axes).sum(-1).abs()  # [..., 4]
    return (gap < extent(h1, s1) + extent(h2, s2)).all(-1)


def disc_centers(center: Tensor, heading: Tensor, size: Tensor) -> tuple[Tensor, Tensor]:
    """(centres [..., D, 2], radius [...]) of the D discs that cover each box."""
    length, width = size[..., 0], size[..., 1]
    step = length / NUM_DISCS
    offsets = torch.arange(NUM_DISCS, device=center.device, dtype=center.dtype) - (NUM_DISCS - 1) / 2
    along = offsets * step[..., None]  # [..., D]
    fwd = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    radius = torch.sqrt((step / 2) ** 2 + (width / 2) ** 2)
    return center[..., None, :] + along[..., None] * fwd[..., None, :], radius


def clearance(c1: Tensor, h1: Tensor, s1: Tensor, c2: Tensor, h2: Tensor, s2: Tensor) -> Tensor:
    """Smallest gap [...] between the disc covers of two boxes (negative: they overlap), broadcast."""
    d1, r1 = disc_centers(c1, h1, s1)
    d2, r2 = disc_centers(c2, h2, s2)
    dist = (d1[..., :, None, :] - d2[..., None, :, :]).norm(dim=-1)  # [..., D, D]
    return dist.flatten(-2).amin(-1) - r1 - r2


def interpolate_steps(x: Tensor, f: int, dim: int, angle: bool = False) -> Tensor:
    """Linear interpolation of x along `dim` from J to (J - 1) f + 1 steps (angles: along the shorter
    way round)."""
    x = x.movedim(dim, -1)
    a, b = x[..., :-1], x[..., 1:]
    diff = wrap_angle(b - a) if angle else b - a
    w = torch.arange(f, dtype=x.dtype, device=x.device) / f
    dense = (a[..., None] + w * diff[..., None]).flatten(-2)
    return torch.cat([dense, x[..., -1:]], -1).movedim(-1, dim)


def path_headings(points: Tensor, start: Tensor, mask: Tensor | None = None) -> Tensor:
    """Headings [..., J] along positions [..., J, 2]: point 0 has heading `start` [...], point j the
    direction of the displacement from point j - 1. Displacements shorter than STILL_STEP, or touching an
    unobserved point (`mask` [..., J] False), hold the previous heading (no turning on the spot)."""
    d = points[..., 1:, :] - points[..., :-1, :]
    moving = d.norm(dim=-1) > STILL_STEP
    if mask is not None:
        moving = moving & mask[..., 1:] & mask[..., :-1]
    values = torch.cat([start[..., None], torch.atan2(d[..., 1], d[..., 0])], -1)  # value j: point j
    idx = torch.arange(1, points.shape[-2], device=points.device).expand_as(moving)
    last = torch.where(moving, idx, torch.zeros_like(idx)).cummax(-1).values  # 0: the start heading
    return torch.cat([start[..., None], torch.gather(values, -1, last)], -1)


def lane_boundary(maps: RasterMap, points: Tensor) -> Tensor:
    """Bool [B, ...]: off the drivable area or on a road or lane divider (the edges of a lane)."""
    return ~maps.is_drivable(points) | maps.is_set(points, ROAD_DIVIDER) | maps.is_set(points, LANE_DIVIDER)
