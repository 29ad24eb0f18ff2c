"""Predictor interface (contract): `forward(batch, num_samples) -> Prediction`, `loss(batch) -> dict`."""

from __future__ import annotations

import abc
import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from data.batch import SceneBatch
from models.checkpoint import check_model_config, load_checkpoint, predictor_state


@dataclass(frozen=True)
class FixedMapCodes:
    """Map codes of a batch's agents, valid while only `varying` agents change (`Predictor.varying_agents`).

    Usable for a batch only if it carries the same map image (identity) and agent layout.
    """

    image: Tensor  # the batch's map image (identity checked: a different map disables the codes)
    codes: Tensor  # [B, N, map_dim], computed without grad
    varying: Tensor  # [B, N] agents whose codes are recomputed on every call

    def usable_for(self, batch: SceneBatch, training: bool) -> bool:
        same_layout = self.codes.shape[:2] == batch.agent_mask.shape
        return not training and batch.maps is not None and self.image is batch.maps.image and same_layout


def encode_map(
    batch: SceneBatch,
    mask: Tensor,
    encoder: nn.Module,
    out_dim: int,
    fixed: FixedMapCodes | None,
    training: bool,
    **crop,
) -> Tensor:
    """`encoder` codes [B, N, out_dim] of the agents in `mask` (0 elsewhere), from patches cropped at each
    agent's current position and heading. With usable `fixed` codes (`Predictor.varying_agents`) only
    the varying agents are cropped and encoded; the others' codes were computed on entry."""
    if fixed is not None and fixed.usable_for(batch, training):
        todo = mask & fixed.varying
        codes = torch.where(mask[..., None], fixed.codes.to(batch.hist.dtype), 0.0)
    else:
        todo = mask
        codes = batch.hist.new_zeros(*mask.shape, out_dim)
    patches = batch.maps.select_patches(batch.current, batch.heading[:, :, -1], todo, **crop)
    return codes.index_put(todo.nonzero(as_tuple=True), encoder(patches).to(codes.dtype))  # autocast: bf16


@dataclass(frozen=True)
class Prediction:
    samples: Tensor  # [B, N, K, T, 2], same frame and units as batch.fut
    probs: Tensor | None = None  # [B, N, K], sums to 1 over K where given


class Predictor(nn.Module, abc.ABC):
    """A trajectory predictor over SceneBatches.

    Implementations compute every feature they need (velocities, headings, map patches) from the batch
    inside `forward`, so gradients with respect to `batch.hist` and `batch.heading` see a consistently
    perturbed history. `default_num_samples` is the K that metrics use unless told otherwise.
    """

    default_num_samples: int = 5

    @abc.abstractmethod
    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction: ...

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        """Training losses; the 'loss' entry is optimised. Parameter-free predictors cannot be trained."""
        raise NotImplementedError(
            f"{type(self).__name__} has no training loss (it has no parameters); run it with train=false"
        )

    @contextlib.contextmanager
    def varying_agents(self, batch: SceneBatch, varying: Tensor) -> Iterator[None]:
        """A promise for the calls inside: every batch has `batch`'s shape, maps and masks, and only the
        agents in `varying` [B, N] differ from it (the others keep its values, constant w.r.t. anything
        differentiated). A model may precompute what depends on the other agents alone (AgentFormer: their
        map codes). Attacks make this promise; the default ignores it."""
        yield

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())


def agent_frame(batch: SceneBatch) -> tuple[Tensor, Tensor, Tensor]:
    """Current position [B, N, 2] and heading rotation (cos, sin) [B, N] of every agent."""
    heading = batch.heading[:, :, -1]
    return batch.current, torch.cos(heading), torch.sin(heading)


def to_agent_frame(points: Tensor, center: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Scene-frame points [B, N, ..., 2] -> agent frame (x forward, y left)."""
    extra = points.dim() - center.dim()
    shape = center.shape[:2] + (1,) * extra
    c, s = cos.view(shape), sin.view(shape)
    d = points - center.view(*center.shape[:2], *((1,) * extra), 2)
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def from_agent_frame(points: Tensor, center: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Inverse of `to_agent_frame`."""
    extra = points.dim() - center.dim()
    shape = center.shape[:2] + (1,) * extra
    c, s = cos.view(shape), sin.view(shape)
    x, y = points[..., 0], points[..., 1]
    rotated = torch.stack([c * x - s * y, s * x + c * y], dim=-1)
    return rotated + center.view(*center.shape[:2], *((1,) * extra), 2)


def observed_velocity(batch: SceneBatch) -> Tensor:
    """Per-step velocities [B, N, H, 2] from observed positions (0 where a step or its predecessor is
    missing).

    Computed from `batch.hist` so that perturbing the history changes it consistently.
    """
    diff = (batch.hist[:, :, 1:] - batch.hist[:, :, :-1]) / batch.dt
    valid = (batch.hist_mask[:, :, 1:] & batch.hist_mask[:, :, :-1]).unsqueeze(-1)
    vel = torch.where(valid, diff, torch.zeros_like(diff))
    return torch.cat([torch.zeros_like(vel[:, :, :1]), vel], dim=2)


def load_predictor_state(path: str, key: str = "model.predictor_ckpt") -> dict[str, Tensor]:
    """The `predictor.<name>` entries of a Lightning checkpoint, prefix stripped, loaded safely
    (`models.checkpoint`; a stored model config, if any, must be a predictor's); `key` names the config key
    in errors (CheckpointError)."""
    ckpt = load_checkpoint(path, key=key)
    hparams = ckpt.get("hyper_parameters")
    if isinstance(hparams, dict) and hparams.get("model_config") is not None:
        check_model_config(hparams["model_config"], path, key)
    return predictor_state(ckpt, path, key)


def check_predictor(predictor: nn.Module, batch: SceneBatch | None = None, **options) -> list[str]:
    """Does `predictor` keep this protocol (docs/own_predictor.md)? Every check of `models.conformance`
    (shapes, frame, finiteness, gradients, masks, determinism, attack hygiene, loss) on `batch` (default:
    a few generated scenes). Raises `models.conformance.PredictorContractError` listing every problem in
    words; with `raise_errors=False` returns them (an empty list: it passes)."""
    from models.conformance import check_predictor as check

    return check(predictor, batch, **options)
