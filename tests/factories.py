"""Small hand-made SceneBatches for unit tests (no files, no generator)."""

from __future__ import annotations

import torch

from data.batch import VEHICLE, RasterMap, SceneBatch


def make_batch(
    batch_size: int = 3,
    num_agents: int = 4,
    hist_len: int = 4,
    fut_len: int = 12,
    dt: float = 0.5,
    with_maps: bool = True,
    seed: int = 0,
    agents_per_scene: list[int] | None = None,
) -> SceneBatch:
    """Vehicles driving roughly straight at 3-12 m/s with small turns.

    Scene b has agents_per_scene[b] agents (default: num_agents, one fewer in odd scenes)."""
    g = torch.Generator().manual_seed(seed)
    counts = agents_per_scene or [num_agents - (b % 2) for b in range(batch_size)]
    n = max(counts)
    steps = hist_len + fut_len
    speed = 3 + 9 * torch.rand(batch_size, n, 1, generator=g)
    heading0 = torch.rand(batch_size, n, 1, generator=g) * 6.28 - 3.14
    turn = (torch.rand(batch_size, n, 1, generator=g) - 0.5) * 0.1
    t = torch.arange(steps).float().view(1, 1, -1)
    heading = heading0 + turn * t
    vel = torch.stack([torch.cos(heading), torch.sin(heading)], -1) * speed[..., None] * dt
    start = torch.randn(batch_size, n, 1, 2, generator=g) * 15
    pos = start + torch.cumsum(vel, dim=2) - vel[:, :, :1]
    agent_mask = torch.arange(n).view(1, -1) < torch.tensor(counts).view(-1, 1)
    pos = torch.where(agent_mask[..., None, None], pos, torch.zeros_like(pos))
    heading = torch.where(agent_mask[..., None], heading, torch.zeros_like(heading))
    hist_mask = agent_mask[..., None].expand(-1, -1, hist_len).clone()
    fut_mask = agent_mask[..., None].expand(-1, -1, fut_len).clone()
    pred_mask = agent_mask.clone()
    pred_mask[:, 0] = agent_mask[:, 0]
    maps = None
    if with_maps:
        rows = cols = 400
        image = torch.zeros(batch_size, 3, rows, cols, dtype=torch.uint8)
        image[:, 0, 50:350, :] = 255
        image[:, 1, 200, :] = 255
        maps = RasterMap(
            image=image,
            corner=torch.full((batch_size, 2), -200.0 / 3),
            size=torch.tensor([[rows, cols]] * batch_size),
            scale=3.0,
        )
    return SceneBatch(
        hist=pos[:, :, :hist_len].contiguous(),
        hist_mask=hist_mask,
        fut=pos[:, :, hist_len:].contiguous(),
        fut_mask=fut_mask,
        agent_mask=agent_mask,
        pred_mask=pred_mask,
        heading=heading[:, :, :hist_len].contiguous(),
        agent_type=torch.full((batch_size, n), VEHICLE, dtype=torch.long),
        origin=torch.zeros(batch_size, 2),
        dt=dt,
        maps=maps,
        scene_name=[f"toy-{b}" for b in range(batch_size)],
        frame=torch.zeros(batch_size, dtype=torch.long),
    )
