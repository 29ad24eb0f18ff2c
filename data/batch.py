"""SceneBatch: B scenes x N agents, padded and masked, in metres in a per-scene frame (contract).

Every tensor is in a scene frame whose world position is `origin`: world = scene + origin. Padding
values are finite; the masks say what is real. Batches are immutable in spirit: attacks and models
derive new batches with `.replace(...)` and never write into the tensors of an existing one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

# Agent type codes (batch.agent_type).
VEHICLE = 0
PEDESTRIAN = 1

# Raster channels, in this order, for every map source (nuScenes, generator).
DRIVABLE, ROAD_DIVIDER, LANE_DIVIDER = 0, 1, 2


@dataclass(frozen=True)
class RasterMap:
    """One raster per scene, padded to the batch's largest crop.

    `image[b, c, r, k]` is pixel (row r, column k) of scene b; rows run along the scene frame's x axis and
    columns along its y axis (the nuScenes raster convention): pixel centre (r, k) lies at
    x = corner[b, 0] + r / scale, y = corner[b, 1] + k / scale. Pixels outside `size[b]` are padding
    (all channels 0, i.e. not drivable). A batch rotated by `SceneBatch.rotated` keeps its raster and
    records the angle in `rotation`: the (x, y) above are then those of the scene frame rotated back.
    """

    image: Tensor  # [B, 3, R, C] uint8 (0 or 255) or float in [0, 1]
    corner: Tensor  # [B, 2] scene-frame (x, y) of pixel (0, 0)
    size: Tensor  # [B, 2] long, valid (rows, cols) per scene
    scale: float  # pixels per metre
    rotation: Tensor | None = None  # [B] radians the scene frame was rotated by since the raster was made

    def to(self, device: torch.device | str) -> RasterMap:
        rotation = None if self.rotation is None else self.rotation.to(device)
        return dataclasses.replace(
            self,
            image=self.image.to(device),
            corner=self.corner.to(device),
            size=self.size.to(device),
            rotation=rotation,
        )

    def float_image(self, dtype: torch.dtype) -> Tensor:
        """The image as `dtype` in [0, 1], converted once per map object: converting a batch of uint8
        crops costs more than sampling the patches, and an attack samples them at every step."""
        cached = self.__dict__.get("_float_image")
        stale = cached is None or cached.dtype != dtype or cached.device != self.image.device
        # a tensor made under inference_mode cannot be saved for a later backward (attacks)
        if stale or (cached.is_inference() and not torch.is_inference_mode_enabled()):
            cached = self.image.to(dtype)
            if self.image.dtype == torch.uint8:
                cached.div_(255.0)  # in place: the float copy is 100-300 MB for 32 nuScenes scenes
            object.__setattr__(self, "_float_image", cached)  # a cache, not a field: frozen stays true
        return cached

    def pixel_coords(self, points: Tensor) -> Tensor:
        """Scene-frame points [B, ..., 2] -> fractional (row, col) pixel coordinates [B, ..., 2]."""
        lead = (self.corner.shape[0], *([1] * (points.dim() - 2)))
        if self.rotation is not None:
            points = rotate_points(points, -self.rotation.to(points.dtype).view(lead))
        return (points - self.corner.view(*lead, 2)) * self.scale

    def is_drivable(self, points: Tensor) -> Tensor:
        """Bool [B, ...]: does the nearest pixel of each point [B, ..., 2] lie on the drivable area.

        Points outside the raster count as not drivable.
        """
        return self.is_set(points, DRIVABLE)

    def is_set(self, points: Tensor, channel: int) -> Tensor:
        """Bool [B, ...]: is the nearest pixel of each point [B, ..., 2] set in `channel` (outside the
        raster: False)."""
        b = points.shape[0]
        rc = torch.round(self.pixel_coords(points.detach())).long()  # [B, ..., 2]
        flat = rc.reshape(b, -1, 2)
        size = self.size.view(b, 1, 2)
        inside = (flat >= 0).all(-1) & (flat < size).all(-1)
        rows = flat[..., 0].clamp(0, self.image.shape[2] - 1)
        cols = flat[..., 1].clamp(0, self.image.shape[3] - 1)
        layer = self.image[:, channel]  # [B, R, C]
        idx = rows * layer.shape[2] + cols
        values = torch.gather(layer.reshape(b, -1), 1, idx)
        return ((values > 0) & inside).reshape(points.shape[:-1])

    def patches(
        self,
        centers: Tensor,
        headings: Tensor,
        size_px: int = 100,
        resolution: float = 3.0,
        behind_px: int = 10,
    ) -> Tensor:
        """Agent-centric raster patches rotated to each agent's heading, differentiable in both inputs.

        centers [B, N, 2] (scene frame), headings [B, N] (radians) -> [B, N, 3, size_px, size_px] float in
        [0, 1]. Patch row u runs forward (u = behind_px is the agent's position), column v runs to the
        agent's left (v = size_px / 2 is the agent's position); `resolution` is patch pixels per metre.
        AgentFormer's crop (-50..50 px lateral, -10..90 px longitudinal at 3 px/m) is the default.
        """
        bsz, n = centers.shape[:2]
        steps = torch.arange(size_px, device=centers.device, dtype=centers.dtype)
        forward = (steps - behind_px) / resolution  # [P] metres ahead of the agent
        left = (steps - size_px / 2) / resolution  # [P] metres to the agent's left
        cos, sin = torch.cos(headings)[..., None, None], torch.sin(headings)[..., None, None]
        fwd = forward.view(1, 1, -1, 1)
        lat = left.view(1, 1, 1, -1)
        px = centers[..., 0, None, None] + fwd * cos - lat * sin  # [B, N, P, P]
        py = centers[..., 1, None, None] + fwd * sin + lat * cos
        rc = self.pixel_coords(torch.stack([px, py], dim=-1).reshape(bsz, -1, 2))  # [B, N*P*P, 2]
        rows, cols = self.image.shape[2], self.image.shape[3]
        grid = torch.stack(
            [2 * rc[..., 1] / max(cols - 1, 1) - 1, 2 * rc[..., 0] / max(rows - 1, 1) - 1], dim=-1
        ).reshape(bsz, n * size_px, size_px, 2)
        image = self.float_image(centers.dtype)
        out = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return out.reshape(bsz, 3, n, size_px, size_px).permute(0, 2, 1, 3, 4)

    def select_patches(self, centers: Tensor, headings: Tensor, select: Tensor, **crop) -> Tensor:
        """`patches` of the selected agents only: select [B, N] bool -> [S, 3, P, P], S = select.sum(), in
        the order of `select.nonzero()` (row-major); cropping only these is what saves the time."""
        counts = select.sum(1)  # [B]
        width = int(counts.max()) if counts.numel() else 0
        size_px = crop.get("size_px", 100)
        if width == 0:
            return centers.new_zeros(0, self.image.shape[1], size_px, size_px)
        # per scene, the selected agents first (ascending index), then the rest
        order = torch.argsort((~select).to(torch.int8), dim=1, stable=True)[:, :width]  # [B, width]
        valid = torch.arange(width, device=select.device)[None] < counts[:, None]
        picked = self.patches(
            centers.gather(1, order[..., None].expand(-1, -1, 2)), headings.gather(1, order), **crop
        )  # [B, width, 3, P, P]
        return picked[valid]

    def index(self, idx: Tensor | slice | list[int]) -> RasterMap:
        """Select scenes; a float image already converted (`float_image`) is selected too, not converted
        again (an attack on the attacked rows of a batch indexes its raster, a 100-300 MB float tensor
        for 32 nuScenes scenes)."""
        rotation = None if self.rotation is None else self.rotation[idx]
        out = dataclasses.replace(
            self, image=self.image[idx], corner=self.corner[idx], size=self.size[idx], rotation=rotation
        )
        cached = self.__dict__.get("_float_image")
        if cached is not None:
            object.__setattr__(out, "_float_image", cached[idx])
        return out

    def rotated(self, angle: Tensor) -> RasterMap:
        """The same raster seen from a scene frame rotated by `angle` [B] more (radians)."""
        rotation = angle if self.rotation is None else self.rotation + angle
        out = dataclasses.replace(self, rotation=rotation)
        cached = self.__dict__.get("_float_image")
        if cached is not None:  # the same image: keep its conversion
            object.__setattr__(out, "_float_image", cached)
        return out


def rotate_points(points: Tensor, angle: Tensor) -> Tensor:
    """Rotate points [..., 2] about the origin by `angle` (radians, broadcast against points[..., 0])."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = points.unbind(-1)
    return torch.stack([cos * x - sin * y, sin * x + cos * y], -1)


@dataclass(frozen=True)
class DenseStates:
    """True dense states from the scene generator (10 Hz), for checking reconstruction.

    `states[b, n, j]` = (x, y, heading, speed, acceleration, curvature) at time
    `(j - hist_steps + 1) * dt` relative to the current frame (j = hist_steps - 1 is the current time).
    """

    states: Tensor  # [B, N, J, 6]
    dt: float
    hist_steps: int  # number of dense samples up to and including the current time

    def to(self, device: torch.device | str) -> DenseStates:
        return dataclasses.replace(self, states=self.states.to(device))

    def index(self, idx: Tensor | slice | list[int]) -> DenseStates:
        return dataclasses.replace(self, states=self.states[idx])


@dataclass(frozen=True)
class SceneBatch:
    """B scenes x N agents (contract). H history steps ending at the current frame, T future steps."""

    hist: Tensor  # [B, N, H, 2] positions, scene frame, metres; the last step is the current frame
    hist_mask: Tensor  # [B, N, H] bool, observed steps
    fut: Tensor  # [B, N, T, 2]
    fut_mask: Tensor  # [B, N, T] bool
    agent_mask: Tensor  # [B, N] bool, real agent vs padding
    pred_mask: Tensor  # [B, N] bool, agents that metrics score
    heading: Tensor  # [B, N, H] radians
    agent_type: Tensor  # [B, N] long (VEHICLE, PEDESTRIAN)
    origin: Tensor  # [B, 2] world position of the scene frame's origin
    dt: float  # seconds between steps
    maps: RasterMap | None = None
    dense: DenseStates | None = None
    agent_id: Tensor | None = None  # [B, N] long, track ids from the source (-1 for padding)
    scene_name: list[str] = field(default_factory=list)
    frame: Tensor | None = None  # [B] long, current frame index in the source scene

    @property
    def batch_size(self) -> int:
        return self.hist.shape[0]

    @property
    def num_agents(self) -> int:
        return self.hist.shape[1]

    @property
    def hist_len(self) -> int:
        return self.hist.shape[2]

    @property
    def fut_len(self) -> int:
        return self.fut.shape[2]

    @property
    def device(self) -> torch.device:
        return self.hist.device

    @property
    def current(self) -> Tensor:
        """[B, N, 2] positions at the current frame."""
        return self.hist[:, :, -1]

    def replace(self, **changes) -> SceneBatch:
        """A new batch with some fields replaced; the original is left untouched."""
        return dataclasses.replace(self, **changes)

    def rotated(self, angle: Tensor) -> SceneBatch:
        """The scenes rotated about their frame's origin by `angle` [B] (radians): positions, headings,
        dense states and the map lookups (`RasterMap.rotation`) together, so every model input is the
        same scene seen turned (Trajectron++'s rotation augmentation). `origin` is left as it is; the
        world position of a rotated scene-frame point p is rotate(p, -angle) + origin."""
        angle = angle.to(self.hist.dtype)
        per_agent = angle[:, None, None]
        changes: dict = {
            "hist": rotate_points(self.hist, per_agent),
            "fut": rotate_points(self.fut, per_agent),
            "heading": self.heading + per_agent,
        }
        if self.maps is not None:
            changes["maps"] = self.maps.rotated(angle)
        if self.dense is not None:
            states = self.dense.states
            xy = rotate_points(states[..., :2], per_agent.to(states.dtype))
            heading = states[..., 2:3] + per_agent[..., None].to(states.dtype)
            changes["dense"] = self.dense.__class__(
                torch.cat([xy, heading, states[..., 3:]], -1), self.dense.dt, self.dense.hist_steps
            )
        return self.replace(**changes)

    def to(self, device: torch.device | str) -> SceneBatch:
        changes = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor | RasterMap | DenseStates):
                changes[f.name] = value.to(device)
        return dataclasses.replace(self, **changes)

    def index(self, idx: Tensor | slice | list[int]) -> SceneBatch:
        """Select scenes (first dimension)."""
        if isinstance(idx, Tensor) and idx.dtype == torch.bool:
            idx = idx.nonzero().flatten()
        changes = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor | RasterMap | DenseStates):
                changes[f.name] = value[idx] if isinstance(value, Tensor) else value.index(idx)
        names = self.scene_name
        if names:
            positions = range(len(names))[idx] if isinstance(idx, slice) else torch.as_tensor(idx).tolist()
            changes["scene_name"] = [names[i] for i in positions]
        return dataclasses.replace(self, **changes)

    def validate(self) -> None:
        """Raise ValueError if shapes or masks are inconsistent (cheap; used by tests and loaders)."""
        b, n, h, _ = self.hist.shape
        t = self.fut.shape[2]
        expected = {
            "hist_mask": (b, n, h),
            "fut": (b, n, t, 2),
            "fut_mask": (b, n, t),
            "agent_mask": (b, n),
            "pred_mask": (b, n),
            "heading": (b, n, h),
            "agent_type": (b, n),
            "origin": (b, 2),
        }
        for name, shape in expected.items():
            actual = tuple(getattr(self, name).shape)
            if actual != shape:
                raise ValueError(f"SceneBatch.{name} has shape {actual}, expected {shape}")
        if bool((self.pred_mask & ~self.agent_mask).any()):
            raise ValueError("SceneBatch.pred_mask marks padding agents")
        for name in ("hist", "fut", "heading"):
            if not bool(torch.isfinite(getattr(self, name)).all()):
                raise ValueError(f"SceneBatch.{name} holds non-finite values")
        if not math.isfinite(self.dt) or self.dt <= 0:
            raise ValueError(f"SceneBatch.dt must be positive, got {self.dt}")
