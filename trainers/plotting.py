"""Figures of scenes: map, histories, ground truth and predicted samples (optionally an attack's history)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from data.batch import DRIVABLE, SceneBatch  # noqa: E402


def plot_scenes(
    batch: SceneBatch,
    samples: torch.Tensor,
    max_scenes: int = 4,
    adv_samples: torch.Tensor | None = None,
    adv_batch: SceneBatch | None = None,
    adv_index: torch.Tensor | None = None,
    title: str = "",
) -> Figure:
    """One panel per scene (first `max_scenes`). samples [B, N, K, T, 2] in the batch's scene frame."""
    count = min(max_scenes, batch.batch_size)
    fig, axes = plt.subplots(1, count, figsize=(4.2 * count, 4.2), squeeze=False)
    for b, ax in enumerate(axes[0]):
        _draw_scene(ax, batch, samples, b, adv_samples, adv_batch, adv_index)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _draw_scene(ax, batch, samples, b, adv_samples, adv_batch, adv_index) -> None:
    agents = batch.agent_mask[b].cpu().numpy()
    hist = batch.hist[b].detach().cpu().numpy()
    fut = batch.fut[b].detach().cpu().numpy()
    pred = samples[b].detach().cpu().numpy()
    scored = batch.pred_mask[b].cpu().numpy()
    points = np.concatenate([hist[agents].reshape(-1, 2), fut[agents].reshape(-1, 2)])
    lo, hi = points.min(0) - 10, points.max(0) + 10
    if batch.maps is not None:
        m = batch.maps
        rows, cols = (int(v) for v in m.size[b])
        drivable = m.image[b, DRIVABLE, :rows, :cols].float().cpu().numpy()
        x0, y0 = (float(v) for v in m.corner[b])
        extent = (x0, x0 + rows / m.scale, y0, y0 + cols / m.scale)
        # image rows run along x: show the transposed raster with x horizontal
        ax.imshow(drivable.T, origin="lower", extent=extent, cmap="Greys", alpha=0.25, vmin=0, vmax=255)
    for n in np.flatnonzero(agents):
        ax.plot(hist[n, :, 0], hist[n, :, 1], "-", color="tab:blue", lw=1.5)
        if scored[n]:
            ax.plot(fut[n, :, 0], fut[n, :, 1], "-", color="tab:green", lw=1.5)
            for k in range(pred.shape[1]):
                ax.plot(pred[n, k, :, 0], pred[n, k, :, 1], "-", color="tab:red", lw=0.7, alpha=0.7)
        ax.plot(hist[n, -1, 0], hist[n, -1, 1], "o", color="tab:blue", ms=3)
    if adv_batch is not None and adv_index is not None:
        a = int(adv_index[b])
        if a >= 0:
            adv_hist = adv_batch.hist[b, a].detach().cpu().numpy()
            ax.plot(adv_hist[:, 0], adv_hist[:, 1], "-", color="tab:purple", lw=2.0)
            ax.plot(hist[a, :, 0], hist[a, :, 1], "--", color="tab:blue", lw=1.0)
            if adv_samples is not None:
                adv = adv_samples[b].detach().cpu().numpy()
                for n in np.flatnonzero(scored):
                    for k in range(adv.shape[1]):
                        ax.plot(adv[n, k, :, 0], adv[n, k, :, 1], "-", color="tab:orange", lw=0.7, alpha=0.7)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    name = batch.scene_name[b] if batch.scene_name else f"scene {b}"
    ax.set_title(f"{name} @ {int(batch.frame[b]) if batch.frame is not None else ''}", fontsize=8)
    ax.tick_params(labelsize=6)
