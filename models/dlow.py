"""DLow sampler for AgentFormer (stage 2; Yuan & Kitani, ECCV 2020, as used by AgentFormer).

A frozen stage-1 AgentFormer (trainable with `finetune_predictor`, for robust fine-tuning of the whole
released predictor) encodes the scene; a Q-net maps each agent's pooled context to K latent codes
(z_k = b_k, the mean, in training and at inference: the original's `share_eps` + `train_w_mean`; the scale
A_k only enters the KL term), which the frozen decoder turns into K diverse futures. Losses: KL to the
learned prior (weight 0.1, per-scene free bits 10), diversity exp(-d^2 / scale) over sample pairs, and
best-of-K reconstruction (weight 5). This is the model the AdvDO paper attacks.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from data.batch import SceneBatch
from models.agentformer import (
    AgentFormer,
    clamped_scene_kl,
    mlp,
    per_scene_mean,
    scene_average,
)
from models.base import Prediction, Predictor, load_predictor_state
from models.checkpoint import CheckpointError, load_checkpoint, load_weights, stored_model_config

STAGE1 = "a stage-1 AgentFormer checkpoint (python train.py experiment=agentformer_nuscenes ...)"


def stage1_architecture(path: str, key: str = "model.predictor_ckpt") -> dict[str, Any]:
    """AgentFormer constructor kwargs stored in a stage-1 TrajectoryModule checkpoint (`model_config`),
    loaded safely (`models.checkpoint`)."""
    ckpt = load_checkpoint(path, key=key, expected=STAGE1)
    hint = "give its architecture as model.predictor"
    config = stored_model_config(ckpt, path, key, hint=hint)
    target = config.pop("_target_", "")
    if not target.endswith("agentformer.AgentFormer"):
        raise CheckpointError(path, key, f"holds a {target} model; {hint}", STAGE1)
    return config


class AgentFormerDLow(Predictor):
    """Frozen stage-1 AgentFormer + DLow Q-net giving exactly `num_samples` futures per agent."""

    def __init__(
        self,
        predictor: Mapping[str, Any] | None = None,
        predictor_ckpt: str | None = None,
        num_samples: int = 5,
        qnet_mlp: tuple[int, ...] | list[int] = (512, 256),
        kl_weight: float = 0.1,
        kl_clip: float = 10.0,
        diversity_weight: float = 1.0,
        diversity_scale: float = 2.0,
        recon_weight: float = 5.0,
        finetune_predictor: bool = False,
    ) -> None:
        super().__init__()
        if predictor is None:
            if predictor_ckpt is None:
                raise ValueError(
                    "the DLow stage needs model.predictor_ckpt (a stage-1 AgentFormer checkpoint) or the "
                    "stage-1 architecture as model.predictor"
                )
            predictor = stage1_architecture(predictor_ckpt)
            try:
                self.predictor = AgentFormer(**dict(predictor))
            except TypeError as err:
                raise CheckpointError(
                    predictor_ckpt,
                    "model.predictor_ckpt",
                    f"its model config does not fit AgentFormer ({err})",
                    STAGE1,
                ) from None
        else:
            self.predictor = AgentFormer(**dict(predictor))
        # True once stage-1 weights are in: from predictor_ckpt here, or restored with a DLow checkpoint.
        self.register_buffer("predictor_loaded", torch.tensor(False))
        if predictor_ckpt is not None:
            load_weights(
                self.predictor,
                load_predictor_state(predictor_ckpt),
                predictor_ckpt,
                "model.predictor_ckpt",
                what="the stage-1 architecture (model.predictor)",
            )
            self.predictor_loaded.fill_(True)
        # the recipe's stage 2 trains the Q-net alone; robust fine-tuning may train stage 1 with it (its
        # modules still run in eval mode: no dropout, no scene rotation, as the Q-net was trained with)
        self.predictor.requires_grad_(finetune_predictor)
        self.predictor.eval()
        self.default_num_samples = num_samples
        self.z_dim = self.predictor.z_dim
        d_model = self.predictor.p_z_net.in_features
        self.q_mlp, hidden = mlp(d_model, list(qnet_mlp), nn.Tanh)
        for layer in self.q_mlp:  # the original's MLP class initialises N(0, 0.01)
            if isinstance(layer, nn.Linear):
                nn.init.normal_(layer.weight, 0.0, 0.01)
                nn.init.zeros_(layer.bias)
        self.q_A = nn.Linear(hidden, num_samples * self.z_dim)
        self.q_b = nn.Linear(hidden, num_samples * self.z_dim)
        self.kl_weight, self.kl_clip = kl_weight, kl_clip
        self.diversity_weight, self.diversity_scale = diversity_weight, diversity_scale
        self.recon_weight = recon_weight

    def train(self, mode: bool = True) -> AgentFormerDLow:
        """The stage-1 predictor always runs in eval mode (no dropout, no scene rotation)."""
        super().train(mode)
        self.predictor.eval()
        return self

    @contextlib.contextmanager
    def varying_agents(self, batch: SceneBatch, varying: Tensor) -> Iterator[None]:
        """The frozen predictor's precomputation (its map codes) applies unchanged."""
        with self.predictor.varying_agents(batch, varying):
            yield

    def param_groups(self, lr: float) -> list[dict]:
        return [{"params": [p for p in self.parameters() if p.requires_grad], "lr": lr}]

    def _codes(self, batch: SceneBatch) -> tuple[Any, Tensor, Tensor]:
        if not bool(self.predictor_loaded):
            raise ValueError(
                "model.predictor_ckpt is not set: the DLow stage needs a trained stage-1 AgentFormer"
            )
        ctx = self.predictor.context(batch)
        b, n = ctx.agent_mask.shape
        h = self.q_mlp(ctx.agent_context)
        a = self.q_A(h).view(b, n, self.default_num_samples, self.z_dim)
        mu = self.q_b(h).view(b, n, self.default_num_samples, self.z_dim)
        return ctx, a, mu

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        k = self.default_num_samples
        if num_samples is not None and num_samples != k:
            raise ValueError(
                f"AgentFormerDLow produces exactly model.num_samples={k} samples, asked for {num_samples}"
            )
        ctx, _, z = self._codes(batch)
        p = self.predictor
        samples = p.decode(ctx, z) * p.traj_scale + ctx.origin[:, None, None, None]
        probs = torch.full(samples.shape[:3], 1.0 / k, device=samples.device, dtype=samples.dtype)
        return Prediction(samples=samples, probs=probs)

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        p = self.predictor
        ctx, a, z = self._codes(batch)
        pred = p.decode(ctx, z)  # [B, N, K, T, 2], scene-normalised
        agents = batch.agent_mask & batch.fut_mask.any(-1)
        p_mu, p_logvar = p.prior(ctx)
        q_logvar = (a**2 + 1e-8).log()
        kld = clamped_scene_kl(z, q_logvar, p_mu[:, :, None], p_logvar[:, :, None], agents, self.kl_clip)
        flat = pred.flatten(-2)  # [B, N, K, T*2]
        d2 = ((flat[:, :, :, None] - flat[:, :, None]) ** 2).sum(-1)  # [B, N, K, K]
        k = flat.shape[2]
        pairs = torch.triu(torch.ones(k, k, dtype=torch.bool, device=flat.device), diagonal=1)
        diverse = (-d2[..., pairs] / self.diversity_scale).exp().mean(-1)  # [B, N]
        diversity = scene_average(per_scene_mean(diverse, agents), agents)
        fut = p.future_targets(batch, ctx.origin, None)
        fmask = batch.fut_mask[:, :, None, :, None].to(pred.dtype)
        err = (((pred - fut[:, :, None]) ** 2) * fmask).sum((-1, -2)).amin(-1)  # [B, N]
        recon = scene_average(per_scene_mean(err, agents), agents)
        loss = self.kl_weight * kld + self.diversity_weight * diversity + self.recon_weight * recon
        return {"loss": loss, "kld": kld, "diversity": diversity, "recon": recon}
