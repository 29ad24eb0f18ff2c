"""A predictor of your own, plugged into the framework from the outside (docs/own_predictor.md).

`GaussianGRU`: a GRU reads each agent's history in the agent's own frame (origin at its current position,
x along its current heading); a Gaussian head gives, for every future step, the mean and standard
deviation of that step's displacement. The K samples are cumulative sums of displacement draws
(reparameterised, so they are differentiable in the history, which the attacks need); the loss is the
Gaussian negative log-likelihood of the true displacements. No map, no interaction: a baseline to replace
with your model.

Nothing in the framework had to change for it: the class lives here, outside `models/`, and is chosen on
the command line.

    python train.py model=custom model._target_=examples.own_predictor.GaussianGRU regime=benign
    python eval.py ckpt_path=<run dir>/checkpoints/last.ckpt attacks=[none,search_star,opt_init]
    python train.py model=custom model._target_=examples.own_predictor.GaussianGRU experiment=rob_ours

`model=custom` (conf/model/custom.yaml) passes `hist_len`, `fut_len` and `num_samples` from the data
config; add your own constructor arguments with `+model.<name>=<value>` (e.g. `+model.hidden=32`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from data.batch import SceneBatch
from models.base import Prediction, Predictor, agent_frame, from_agent_frame, to_agent_frame


class GaussianGRU(Predictor):
    """GRU encoder + per-step Gaussian displacement head; samples [B, N, K, T, 2] in the scene frame."""

    def __init__(
        self,
        hist_len: int = 4,
        fut_len: int = 12,
        num_samples: int = 5,
        hidden: int = 64,
        scale: float = 5.0,
        min_std: float = 0.05,
    ) -> None:
        super().__init__()
        self.hist_len, self.fut_len = hist_len, fut_len
        self.default_num_samples = num_samples  # the K that metrics and attacks use unless told otherwise
        self.scale, self.min_std = scale, min_std  # metres: input / output normalisation, smallest std
        self.input = nn.Linear(5, hidden)  # (x, y, dx, dy, observed) per history step
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 4 * fut_len))

    def gaussian(self, batch: SceneBatch) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor, Tensor]]:
        """Mean and std [B, N, T, 2] of each future step's displacement (agent frame, metres), the frames.

        Every feature comes from `batch.hist` / `batch.heading` here, so a perturbed history is seen
        consistently; values at unobserved steps (`hist_mask` false) and of padded agents are never used
        unmasked (torch.where, not a product: no NaN can leak in or out).
        """
        frame = agent_frame(batch)  # current position [B, N, 2], cos / sin of the current heading [B, N]
        observed = batch.hist_mask.unsqueeze(-1)  # [B, N, H, 1]
        hist = to_agent_frame(batch.hist, *frame) / self.scale
        hist = torch.where(observed, hist, torch.zeros_like(hist))
        step = hist - hist.roll(1, dims=2)
        both = observed & observed.roll(1, dims=2)
        both[:, :, 0] = False
        step = torch.where(both, step, torch.zeros_like(step))
        feats = torch.cat([hist, step, observed.to(hist.dtype)], dim=-1)  # [B, N, H, 5]
        b, n, h, _ = feats.shape
        # cuDNN RNNs cannot backpropagate in eval mode, which the attacks need: the native kernel then
        with torch.backends.cudnn.flags(enabled=self.training):
            _, state = self.gru(torch.relu(self.input(feats.reshape(b * n, h, -1))))
        out = self.head(state[-1]).reshape(b, n, self.fut_len, 4)
        mean = out[..., :2] * self.scale
        std = F.softplus(out[..., 2:]) * self.scale + self.min_std
        return mean, std, frame

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        k = num_samples or self.default_num_samples
        mean, std, frame = self.gaussian(batch)
        # torch's global generator: the framework seeds it around every evaluation and attack
        eps = torch.randn(*mean.shape[:2], k, *mean.shape[2:], device=mean.device, dtype=mean.dtype)
        steps = mean[:, :, None] + std[:, :, None] * eps  # [B, N, K, T, 2]
        return Prediction(samples=from_agent_frame(steps.cumsum(dim=3), *frame))

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        mean, std, frame = self.gaussian(batch)
        fut = to_agent_frame(batch.fut, *frame)  # [B, N, T, 2]; the current position is (0, 0) here
        step = fut - torch.cat([torch.zeros_like(fut[:, :, :1]), fut[:, :, :-1]], dim=2)
        valid = batch.fut_mask & batch.agent_mask[..., None]
        valid = valid & torch.cat([torch.ones_like(valid[:, :, :1]), valid[:, :, :-1]], dim=2)
        nll = (0.5 * ((step - mean) / std) ** 2 + torch.log(std / self.scale)).sum(-1)  # [B, N, T]
        count = valid.sum().clamp(min=1)
        nll = torch.where(valid, nll, torch.zeros_like(nll)).sum() / count
        error = (mean.cumsum(dim=2) - fut).norm(dim=-1)
        ade = torch.where(valid, error, torch.zeros_like(error)).sum() / count
        return {"loss": nll, "nll": nll, "ade_mean": ade.detach()}
