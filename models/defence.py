"""Test-time defences: a predictor wrapper around ANY predictor (`eval.py defence=...`, docs/defences.md).

- `RandomizedSmoothing` (Schumann et al. 2026, arXiv 2603.10821, `conf/defence/randomized_smoothing.yaml`):
  N noisy copies of the observed history, stacked along the batch dimension and predicted in ONE call of
  the wrapped predictor; output sample k is the mean over the copies of their sample k.
- `TrajectorySmoothing` (Zhang et al., CVPR 2022, `conf/defence/trajectory_smoothing.yaml`): a 3-point
  moving average of every fully observed history before prediction.

Both are `Predictor`s: differentiable w.r.t. `batch.hist` (gradient attacks go through them), with the
wrapped model's `default_num_samples`, `loss` and attributes (`use_map`, ...; read through). The
randomized one draws its noise from torch's global generator at every call, so the evaluation's seeded
draws and an attack's expectation over transformation (`attack.eot`) see fresh noise per call;
`check_attacks` refuses attacks that would freeze it.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from advdo.dynamics import rollout, unwrap
from advdo.reconstruct import initial_guess
from data.batch import RasterMap, SceneBatch
from models.base import Prediction, Predictor

log = logging.getLogger(__name__)

NOISES = ("positions", "controls")
AGENTS = ("scored", "all")
DENSE_FACTOR = 5  # dense control steps per observation step of noise=controls (the attacks' factor)
MIN_MEAN_SPEED = 1.0  # m/s: floor of the speed that turns a lateral std (m) into a curvature std (1/m)


@dataclass(frozen=True)
class RepeatedRaster(RasterMap):
    """`copies` copy-major repeats of `base`'s B scenes (row c * B + b shows scene b) without copying the
    image: the noisy copies of a batch share its raster (N copies of a 32-scene generator batch would
    otherwise hold 1.3 GB of uint8 and 5 GB of float pixels).

    Per-row fields (`corner`, `size`, `rotation`) are repeated; `image` is `base.image` ([B, 3, R, C], not
    one per row). Patches and pixel look-ups fold the copies into the sampled points and run on `base`,
    so they equal those of the materialised repeat (`base.index(arange(B).repeat(copies))`); `index` and
    `rotated` return materialised rasters.
    """

    base: RasterMap | None = None
    copies: int = 1

    @classmethod
    def of(cls, base: RasterMap, copies: int) -> RepeatedRaster:
        def rep(t: Tensor | None) -> Tensor | None:
            return None if t is None else t.repeat(copies, *([1] * (t.dim() - 1)))

        return cls(
            image=base.image,
            corner=rep(base.corner),
            size=rep(base.size),
            scale=base.scale,
            rotation=rep(base.rotation),
            base=base,
            copies=copies,
        )

    def _fold(self, x: Tensor) -> Tensor:
        """Rows [copies * B, M, ...] -> [B, copies * M, ...] (each scene's copies side by side)."""
        b = self.base.corner.shape[0]
        x = x.reshape(self.copies, b, *x.shape[1:]).transpose(0, 1)
        return x.reshape(b, self.copies * x.shape[2], *x.shape[3:])

    def _unfold(self, x: Tensor, m: int) -> Tensor:
        """Inverse of `_fold` for an output [B, copies * m, ...]."""
        b = x.shape[0]
        x = x.reshape(b, self.copies, m, *x.shape[2:]).transpose(0, 1)
        return x.reshape(self.copies * b, m, *x.shape[3:])

    def float_image(self, dtype: torch.dtype) -> Tensor:
        return self.base.float_image(dtype)  # the base's cached conversion, shared with the input batch

    def is_set(self, points: Tensor, channel: int) -> Tensor:
        flat = points.reshape(points.shape[0], -1, 2)
        values = self.base.is_set(self._fold(flat), channel)  # [B, copies * M]
        return self._unfold(values, flat.shape[1]).reshape(points.shape[:-1])

    def patches(self, centers: Tensor, headings: Tensor, **crop) -> Tensor:
        """`RasterMap.patches` (its crop keywords and defaults) of the copies, sampled from `base`."""
        n = centers.shape[1]
        out = self.base.patches(self._fold(centers), self._fold(headings), **crop)
        return self._unfold(out, n)  # [copies * B, N, 3, P, P]

    def to(self, device: torch.device | str) -> RepeatedRaster:
        return RepeatedRaster.of(self.base.to(device), self.copies)

    def index(self, idx: Tensor | slice | list[int]) -> RasterMap:
        rows = torch.arange(self.corner.shape[0], device=self.corner.device)[idx]
        return self.base.index(rows % self.base.corner.shape[0])

    def rotated(self, angle: Tensor) -> RasterMap:
        return self.index(slice(None)).rotated(angle)


def stack_copies(batch: SceneBatch, hist: Tensor, heading: Tensor) -> SceneBatch:
    """One batch of the N copies hist [N, B, A, H, 2], heading [N, B, A, H] of `batch`: N * B scenes,
    copy-major (scene b of copy c is row c * B + b); everything else repeated, the raster shared."""
    n, b = hist.shape[:2]
    rows = torch.arange(b, device=batch.device).repeat(n)
    return (
        batch.replace(maps=None)
        .index(rows)
        .replace(
            hist=hist.flatten(0, 1),
            heading=heading.flatten(0, 1),
            maps=None if batch.maps is None else RepeatedRaster.of(batch.maps, n),
        )
    )


class Defence(Predictor):
    """A predictor seen through a test-time defence. Reads of attributes the wrapper lacks (`use_map`,
    `fut_len`, ...) go to the wrapped predictor; `loss` is the wrapped predictor's (defences are test-time:
    train the model itself)."""

    randomized = False  # does forward draw random numbers of its own (check_attacks)

    def __init__(self, predictor: nn.Module) -> None:
        super().__init__()
        self.predictor = predictor

    @property
    def default_num_samples(self) -> int:
        return getattr(self.predictor, "default_num_samples", Predictor.default_num_samples)

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        return self.predictor.loss(batch)

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name == "predictor" or name.startswith("_"):
                raise
            return getattr(self.predictor, name)


class RandomizedSmoothing(Defence):
    """Randomized smoothing after Schumann et al. 2026 (their `random_smoothing` and `predict_method`).

    Noise: `noise="positions"`: i.i.d. N(0, sigma^2) on x and y of every observed step (`hist_mask`) of
    the smoothed agents (`agents="scored"`: `pred_mask`, their `pred_agents_only=True`; `"all"`: every real
    agent); heading, map, future and padding untouched. `noise="controls"` (after their `control_matched`):
    Gaussian noise on the dense controls (acceleration, curvature; `DENSE_FACTOR` steps per observation,
    from `advdo.reconstruct.initial_guess`: the spline through the observations and its exact bicycle-model
    inverse), integrated forward from the fitted oldest state; each copy's history and heading move by the
    change of that rollout at the observation times (as AdvDO's `with_rollout_change`), so a copy is
    the original plus a bicycle-model perturbation (positions and headings consistent), not clipped to
    the hard bounds (neither are theirs). The control stds follow their calibration: the current position
    moves by about sigma along track (acceleration std sigma / (dt_d^2 sqrt(sum_{m<L} m^2)), L dense steps
    of dt_d) and across track (curvature std = that / v^2, v the agent's mean fitted speed, at least
    `MIN_MEAN_SPEED`), to first order.

    Aggregation (their variant): the wrapped predictor draws K samples for each of the N copies (one call
    on N * B scenes); output sample k is the mean over the N copies of their sample k (`probs`, where given,
    the mean of the copies' probs). For a model whose K samples are independent draws this averages N
    unrelated draws per k, which pulls the K outputs towards the model's mean prediction.

    The noise comes from torch's global generator at every call: seeded evaluation draws are reproducible,
    an attack with `eot = E` averages E fresh noise draws per step. `varying_agents` is not passed on: the
    noise changes every agent at every call, so the promise would not hold for the wrapped model.
    """

    randomized = True

    def __init__(
        self,
        predictor: nn.Module,
        sigma: float = 0.25,
        copies: int = 20,
        noise: str = "positions",
        agents: str = "scored",
    ) -> None:
        super().__init__(predictor)
        if not sigma > 0:
            raise ValueError(f"defence.sigma must be > 0 (metres), got {sigma}")
        if copies < 1:
            raise ValueError(f"defence.copies must be >= 1, got {copies}")
        if noise not in NOISES:
            raise ValueError(f"defence.noise must be one of {NOISES}, got {noise!r}")
        if agents not in AGENTS:
            raise ValueError(f"defence.agents must be one of {AGENTS}, got {agents!r}")
        self.sigma, self.copies, self.noise, self.agents = float(sigma), int(copies), noise, agents

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}, copies={self.copies}, noise={self.noise}, agents={self.agents}"

    def noised_steps(self, batch: SceneBatch) -> Tensor:
        """[B, A, H] bool: the observed steps of the smoothed agents."""
        agents = batch.agent_mask & batch.pred_mask if self.agents == "scored" else batch.agent_mask
        return batch.hist_mask & agents[..., None]

    def noisy_histories(self, batch: SceneBatch) -> tuple[Tensor, Tensor]:
        """The N copies' history [N, B, A, H, 2] and heading [N, B, A, H]."""
        steps = self.noised_steps(batch)
        if self.noise == "positions":
            eps = torch.randn((self.copies, *batch.hist.shape), dtype=batch.hist.dtype, device=batch.device)
            hist = torch.where(steps[..., None], batch.hist + self.sigma * eps, batch.hist)
            return hist, batch.heading.expand(self.copies, *batch.heading.shape)
        change = self.control_change(batch)  # [N, B, A, H, 4]
        hist = torch.where(steps[..., None], batch.hist + change[..., :2], batch.hist)
        heading = torch.where(steps, batch.heading + change[..., 2], batch.heading)
        return hist, heading

    def control_change(self, batch: SceneBatch) -> Tensor:
        """Change [N, B, A, H, 4] of the bicycle rollout at the observation times under noisy controls."""
        if batch.hist_len < 2:
            raise ValueError(f"defence.noise=controls needs histories of >= 2 steps, got {batch.hist_len}")
        f, dense_dt = DENSE_FACTOR, batch.dt / DENSE_FACTOR
        s0, controls = initial_guess(batch.hist, batch.hist_mask, batch.dt, f, batch.heading)
        reference = rollout(s0, controls, dense_dt)  # [B, A, J, 4]
        steps = controls.shape[-2]  # L dense steps
        acc_std = self.sigma / (dense_dt**2 * math.sqrt((steps - 1) * steps * (2 * steps - 1) / 6))
        speed = reference[..., 3].abs().mean(-1).clamp(min=MIN_MEAN_SPEED)  # [B, A]
        std = torch.stack([torch.full_like(speed, acc_std), acc_std / speed**2], -1)[..., None, :]
        eps = torch.randn((self.copies, *controls.shape), dtype=controls.dtype, device=controls.device)
        states = rollout(s0, controls + eps * std, dense_dt)  # [N, B, A, J, 4]
        return (states - reference)[..., ::f, :]

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        k = num_samples or self.default_num_samples
        n, b = self.copies, batch.batch_size
        hist, heading = self.noisy_histories(batch)
        pred = self.predictor(stack_copies(batch, hist, heading), num_samples=k)  # [N * B, A, K, T, 2]
        samples = pred.samples.reshape(n, b, *pred.samples.shape[1:]).mean(0)  # [B, A, K, T, 2]
        probs = None if pred.probs is None else pred.probs.reshape(n, b, *pred.probs.shape[1:]).mean(0)
        return Prediction(samples=samples, probs=probs)


def moving_average(x: Tensor) -> Tensor:
    """3-point moving average along dim 2 of x [B, A, H, ...]: interior steps (x[t-1] + x[t] + x[t+1]) / 3
    from the unsmoothed values, the first and last step unchanged (Zhang et al.'s `smooth_tensor`)."""
    interior = (x[:, :, :-2] + x[:, :, 1:-1] + x[:, :, 2:]) / 3
    return torch.cat([x[:, :, :1], interior, x[:, :, -1:]], dim=2)


def anomaly_score(hist: Tensor) -> Tensor:
    """Zhang et al.'s `variance_based_detect` score [B, A] of histories [B, A, H, 2] (H >= 3): the spread of
    the per-step accelerations over the mean squared per-step displacement, both summed over the H - 2
    acceleration steps' count (their normalisation); 0 for an agent that does not move."""
    v = hist[:, :, 1:] - hist[:, :, :-1]
    a = v[:, :, 1:] - v[:, :, :-1]
    count = a.shape[2]
    spread = (a - a.mean(2, keepdim=True)).square().sum((-1, -2)) / count
    speed2 = v.square().sum((-1, -2)) / count
    return torch.where(speed2 > 0, spread / speed2.clamp(min=1e-12), torch.zeros_like(spread))


class TrajectorySmoothing(Defence):
    """Test-time trajectory smoothing after Zhang et al., CVPR 2022 (zqzqz/AdvTrajectoryPrediction:
    `smooth_tensor`, applied in their model interfaces with `--smooth 2`, or `3` with detection).

    Every real agent observed at all H steps (they skip agents with a missing step) gets its positions and
    heading replaced by the 3-point moving average over time: step t in 1 .. H - 2 becomes the mean of
    steps t - 1, t, t + 1 of the input; the oldest and the current step are unchanged (`moving_average`).
    Headings are averaged unwrapped (they average the raw state columns; unwrapping keeps a turn across
    +-pi from averaging to the opposite direction). `detect_threshold` (their `smooth=3`): only agents whose
    `anomaly_score` exceeds it are smoothed (their ApolloScape value: 0.02); null smooths all of them.
    Deterministic and linear in the history. `varying_agents` is passed on with the smoothed batch: an
    agent's smoothing depends on its own history only, so the promise still holds.
    """

    def __init__(self, predictor: nn.Module, detect_threshold: float | None = None) -> None:
        super().__init__(predictor)
        if detect_threshold is not None and not detect_threshold >= 0:
            raise ValueError(f"defence.detect_threshold must be null or >= 0, got {detect_threshold}")
        self.detect_threshold = None if detect_threshold is None else float(detect_threshold)

    def extra_repr(self) -> str:
        return f"detect_threshold={self.detect_threshold}"

    def smoothed_agents(self, batch: SceneBatch) -> Tensor:
        """[B, A] bool: the agents whose history is smoothed."""
        full = batch.agent_mask & batch.hist_mask.all(-1)
        if self.detect_threshold is not None:
            full = full & (anomaly_score(batch.hist) > self.detect_threshold)
        return full

    def smoothed(self, batch: SceneBatch) -> SceneBatch:
        if batch.hist_len < 3:
            raise ValueError(
                f"defence=trajectory_smoothing needs histories of >= 3 steps, got {batch.hist_len}"
            )
        agents = self.smoothed_agents(batch)
        turned = unwrap(batch.heading)
        heading = batch.heading + (moving_average(turned[..., None])[..., 0] - turned)
        return batch.replace(
            hist=torch.where(agents[..., None, None], moving_average(batch.hist), batch.hist),
            heading=torch.where(agents[..., None], heading, batch.heading),
        )

    def forward(self, batch: SceneBatch, num_samples: int | None = None) -> Prediction:
        return self.predictor(self.smoothed(batch), num_samples=num_samples or self.default_num_samples)

    @contextlib.contextmanager
    def varying_agents(self, batch: SceneBatch, varying: Tensor) -> Iterator[None]:
        hook = getattr(self.predictor, "varying_agents", None)
        with hook(self.smoothed(batch), varying) if hook is not None else contextlib.nullcontext():
            yield


def defended(predictor: nn.Module, config: Mapping | None) -> nn.Module:
    """`predictor` inside the defence of `config` (a `conf/defence` node; None: the predictor itself). A
    config error is raised as the defence's own ValueError naming the key, not inside Hydra's wrapper."""
    if not config:
        return predictor
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(config, predictor=predictor)
    except InstantiationException as err:
        if isinstance(err.__cause__, ValueError | TypeError):
            raise err.__cause__ from None
        raise


def attack_runs(name: str, attack: object) -> list[tuple[str, object]]:
    """(label, attack) of every attack run in a row: an adaptive row's candidate runs, else the row."""
    runs = getattr(attack, "runs", None)
    return [(f"{name} candidate {label}", run) for label, run in runs] if runs else [(name, attack)]


def check_attacks(predictor: nn.Module, attacks: Mapping[str, object]) -> None:
    """Honest evaluation of a randomized defence: refuse attacks that freeze its noise, warn when none
    averages over it (`attack.eot` > 1), since a randomized model looks stronger than it is to an attack
    that optimises against one noise draw (Athalye et al., 2018)."""
    if not getattr(predictor, "randomized", False):
        return
    eot = False
    for name, attack in attacks.items():
        for label, run in attack_runs(name, attack):
            if getattr(run, "fixed_latents", False):
                raise ValueError(
                    f"attack {label}: fixed_latents=true reseeds before every predictor call, so the "
                    f"{type(predictor).__name__} noise is the same draw at every PGD step; set "
                    "fixed_latents=false against a randomized defence (docs/defences.md)"
                )
            eot = eot or getattr(run, "eot", 1) > 1
    if not eot:
        log.warning(
            "no attack averages over the %s noise (attack.eot > 1): add the adaptive attack "
            "(attacks=[...,adaptive]) or an eot attack, or the defence looks stronger than it is",
            type(predictor).__name__,
        )


def describe(predictor: nn.Module) -> str | None:
    """'Name(options)' of a defence, None for an undefended predictor (robustness.md notes)."""
    if not isinstance(predictor, Defence):
        return None
    inner = type(predictor.predictor).__name__
    return f"{type(predictor).__name__}({predictor.extra_repr()}) around {inner}"
