"""Small LSTM encoder-decoder baseline with a per-agent Gaussian latent (a CVAE), so K samples differ.

Each agent is encoded alone in its own frame (current position, x along its current heading), so the
model is translation and rotation invariant and needs no rotation augmentation. Features (positions,
velocities) are computed here from `batch.hist` / `batch.heading`.

Loss: reconstruction from the posterior latent + KL(posterior || learned prior) + best-of-K over prior
samples (the variety loss), all per scored-or-context agent (`agent_mask`), averaged.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from data.batch import SceneBatch
from models.base import Prediction, Predictor, agent_frame, from_agent_frame, to_agent_frame


def backfilled(hist: Tensor, mask: Tensor) -> Tensor:
    """`hist` [B, N, H, 2] with every unobserved step (mask false) holding the nearest later, else earlier,
    observed value: the loaders' fill (`data.tables.backfill`), applied here so that what a batch holds at
    those steps never matters (unchanged on the loaders' batches, bit for bit)."""
    h = mask.shape[-1]
    steps = torch.arange(h, device=mask.device)
    later = torch.where(mask, steps, h).flip(-1).cummin(-1).values.flip(-1)
    earlier = torch.where(mask, steps, -1).cummax(-1).values
    src = torch.where(later < h, later, earlier.clamp(min=0))
    return hist.gather(2, src[..., None].expand_as(hist))


class LSTMPredictor(Predictor):
    def __init__(
        self,
        hist_len: int = 4,
        fut_len: int = 12,
        num_samples: int = 5,
        hidden: int = 64,
        latent: int = 16,
        scale: float = 5.0,
        kl_weight: float = 1.0,
        variety_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.hist_len, self.fut_len = hist_len, fut_len
        self.default_num_samples = num_samples
        self.latent, self.scale = latent, scale
        self.kl_weight, self.variety_weight = kl_weight, variety_weight
        self.input = nn.Linear(5, hidden)  # (x, y, vx, vy, observed)
        self.encoder = nn.LSTM(hidden, hidden, batch_first=True)
        self.prior = nn.Linear(hidden, 2 * latent)
        self.posterior = nn.Sequential(
            nn.Linear(hidden + 2 * fut_len, hidden), nn.ReLU(), nn.Linear(hidden, 2 * latent)
        )
        self.decoder = nn.Sequential(
            nn.Linear(hidden + latent, 2 * hidden),
            nn.ReLU(),
            nn.Linear(2 * hidden, 2 * hidden),
            nn.ReLU(),
            nn.Linear(2 * hidden, 2 * fut_len),
        )

    def encode(self, batch: SceneBatch) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
        """History -> context [B, N, hidden], and the agent frames."""
        frame = agent_frame(batch)
        hist = to_agent_frame(backfilled(batch.hist, batch.hist_mask), *frame) / self.scale  # [B, N, H, 2]
        observed = batch.hist_mask.unsqueeze(-1)
        vel = torch.diff(hist, dim=2, prepend=hist[:, :, :1]) / batch.dt
        vel = torch.where(observed & observed.roll(1, dims=2), vel, torch.zeros_like(vel))
        feats = torch.cat([hist, vel, observed.to(hist.dtype)], dim=-1)  # [B, N, H, 5]
        b, n, h, _ = feats.shape
        # cuDNN RNNs cannot backpropagate in eval mode, which attacks need: use the native kernel then
        with torch.backends.cudnn.flags(enabled=self.training):
            _, (state, _) = self.encoder(torch.relu(self.input(feats.reshape(b * n, h, -1))))
        return state[-1].reshape(b, n, -1), frame

    def decode(self, context: Tensor, z: Tensor, frame: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        """context [B, N, C], z [B, N, K, L] -> scene-frame trajectories [B, N, K, T, 2]."""
        k = z.shape[2]
        x = torch.cat([context[:, :, None].expand(-1, -1, k, -1), z], dim=-1)
        offsets = self.decoder(x).reshape(*z.shape[:3], self.fut_len, 2) * self.scale
        return from_agent_frame(offsets, *frame)

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        k = num_samples or self.default_num_samples
        context, frame = self.encode(batch)
        mu, logvar = self.prior(context).chunk(2, dim=-1)
        eps = torch.randn(*mu.shape[:2], k, self.latent, device=mu.device, dtype=mu.dtype)
        z = mu[:, :, None] + eps * torch.exp(0.5 * logvar)[:, :, None]
        return Prediction(samples=self.decode(context, z, frame))

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        context, frame = self.encode(batch)
        fut = to_agent_frame(batch.fut, *frame) / self.scale  # [B, N, T, 2]
        q_mu, q_logvar = self.posterior(torch.cat([context, fut.flatten(2)], -1)).chunk(2, dim=-1)
        p_mu, p_logvar = self.prior(context).chunk(2, dim=-1)
        z_post = q_mu + torch.randn_like(q_mu) * torch.exp(0.5 * q_logvar)
        k = self.default_num_samples
        eps = torch.randn(*p_mu.shape[:2], k, self.latent, device=p_mu.device, dtype=p_mu.dtype)
        z_prior = p_mu[:, :, None] + eps * torch.exp(0.5 * p_logvar)[:, :, None]
        recon = self.decode(context, torch.cat([z_post[:, :, None], z_prior], dim=2), frame)
        sq = ((recon - batch.fut[:, :, None]) ** 2).sum(-1) * batch.fut_mask[:, :, None]  # [B, N, 1+K, T]
        per_sample = sq.sum(-1) / batch.fut_mask.sum(-1, keepdim=True).clamp(min=1) / self.scale**2
        kl = 0.5 * (p_logvar - q_logvar + (q_logvar.exp() + (q_mu - p_mu) ** 2) / p_logvar.exp() - 1).sum(
            -1
        )  # [B, N]
        real = batch.agent_mask
        count = real.sum().clamp(min=1)

        def masked_mean(x: Tensor) -> Tensor:  # where, not a product: padding may hold inf/nan
            return torch.where(real, x, torch.zeros_like(x)).sum() / count

        mse = masked_mean(per_sample[:, :, 0])
        variety = masked_mean(per_sample[:, :, 1:].amin(-1))
        kld = masked_mean(kl)
        loss = mse + self.kl_weight * kld + self.variety_weight * variety
        return {"loss": loss, "mse": mse, "kl": kld, "variety": variety}
