"""Robustness of a predictor under attacks: prediction and realism metrics per attack, tables, figures.

`evaluate_attacks` runs every attack over the same batches and scores the predictions on each attack's
`result.batch` (its rows may differ from the input's for agent="each"). Key groups of the flat result
dict (K = `num_samples`):

- `minADE_K`, `minFDE_K`, `MR_K`, `MR_steps_K`, `ORR_K`, `ORR_steps_K` (ORR only with maps): all scored
  agents of the **attacked scenes** (those with an adversarial agent; the paper's evaluation frames).
  The choice of scenes and agents depends on the data only, so every attack and every model is scored on
  the same agents. `motion/...`: the adversarial agent; `interaction/...`: the other scored agents of the
  attacked scenes. `benign/...` (also `benign/motion/`, `benign/interaction/`): the same agents predicted
  from the unmodified scenes; `minADE_K_change` / `minFDE_K_change`: relative increase over benign.
- `all_scenes/...`: every scene of the split, skipped ones unchanged (for `none`: the clean test metrics).
- Realism of the adversarial agents' histories in the attacked scenes (`advdo.realism`): `VR`,
  `VR_curvature`, `VR_acceleration`, `VR_speed`; `VR_unattacked`, the floor: the same agents' original
  histories; `VR_candidates`: the share of all candidate adversaries (scored, fully observed, moving) of
  the evaluated scenes whose original history has no bounded fit (they are never attacked,
  `advdo.scenes`); `fit_error` (the adversaries' stage-1 fit, after projection, m);
  `deviation_mean` / `deviation_max` (per history mean / max distance at the observed steps, averaged);
  `within_eps` (AdvDO: share of adversaries whose dense path stays within the attack's eps of the
  original); `reversing` (AdvDO: adversarial dense rollouts with a negative speed, a count);
  `similarity/<dtw|frechet|pcm|area|curve_length>` (means over histories where defined) and
  `similarity_undefined/<name>` (how many histories it was undefined for).
- Planning-aware (docs/planning_metrics.md; single-frame rows): `PI-ADE_K`, `PI-FDE_K`, `PI-MR_K`,
  `PI-ORR_K` (per-agent errors weighted by the ego's planning-cost sensitivity to each agent's
  ground-truth future, the same weights in every row, over the non-ego scored agents of attacked scenes
  with an ego; `benign/PI-...` the same on the benign predictions), `PI_sensitivity_K` (mean weight),
  `PI_effective_agents_K` ((sum w)^2 / sum w^2), `PI_agents`, `no_ego` (attacked scenes
  without an ego); `delta_sensitivity` (the AdvDO appendix's ΔSensitivity of the adversary to the agents
  within 5 m, adversarial minus original, mean over scenes with such agents), `delta_sensitivity_abs`
  (its magnitude), `delta_sensitivity_scenes`, `delta_sensitivity_agents` (how many enter).
- Counts: `scenes` (input), `rows`, `attacked`, `changed` (attacked rows whose history moved),
  `skipped/<reason>`, `agents`, `motion/agents`, `interaction/agents`, `candidates`; `seconds`,
  `scenes_per_s`.

A consecutive-frame attack (`attack.num_frames` = L_p > 1) needs batches with H + L_p - 1 history steps;
its predictions are scored on the L_p windows (`advdo.scenes.consecutive_windows`) and realism on the
whole long history. Predictions of batch i are drawn under `torch.manual_seed(prediction_seed(seed, i))`
(benign and adversarial alike, the global RNG state restored), so a stochastic model's sampling noise
does not count as attack effect and `none` reproduces the clean metrics. The seed is derived, not
`seed + i`: an attack configured with seed s optimises under `manual_seed(s)`, and scoring batch s - seed
under the same seed would hand it the very latent draws it is judged with.
"""

from __future__ import annotations

import contextlib
import math
import re
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from lightning.pytorch.utilities.seed import isolate_rng
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from torch import Tensor, nn

from advdo.bounds import PhysicalBounds
from advdo.realism import SIMILARITIES, curve_similarity, history_deviation, violation_rate
from advdo.scenes import SKIP_NAMES, AttackResult, consecutive_windows
from advdo.seeding import derive_seed
from data.batch import SceneBatch
from planning.cost import PREDICTIVE_COLLISION_WEIGHT, agent_weights, aggregated_sensitivity, nearby_agents
from planning.ego import select_ego
from trainers.metrics import PlanningAwareMetrics, TrajectoryMetrics, per_agent_errors, per_agent_offroad
from trainers.plotting import plot_scenes
from trainers.progress import LogLines, without_terminal

Attack = Callable[[nn.Module, SceneBatch], AttackResult]
# derived-seed purpose of the scored predictions (trainers.regimes uses 1-6, 9, 10; advdo.adaptive 7, 8)
PREDICTIONS = 11
GROUPS = ("", "motion/", "interaction/", "all_scenes/", "benign/", "benign/motion/", "benign/interaction/")
SKIP_REASONS = tuple(SKIP_NAMES.values())
COUNT_KEYS = (
    "scenes",
    "rows",
    "attacked",
    "changed",
    "agents",
    "motion/agents",
    "interaction/agents",
    "candidates",
    "reversing",
    "no_ego",
    "delta_sensitivity_scenes",
    "delta_sensitivity_agents",
)

# the paper's Table 1 columns; "{K}" is replaced by the number of samples
TABLE1_COLUMNS = ("minADE_{K}", "minFDE_{K}", "MR_{K}", "ORR_{K}", "VR", "VR_unattacked")
CHANGE_COLUMNS = (
    "benign/minADE_{K}",
    "minADE_{K}",
    "minADE_{K}_change",
    "benign/minFDE_{K}",
    "minFDE_{K}",
    "minFDE_{K}_change",
)
SPLIT_COLUMNS = tuple(
    f"{g}{m}_{{K}}" for g in ("motion/", "interaction/") for m in ("minADE", "minFDE", "MR", "ORR")
)
STEPS_COLUMNS = ("MR_{K}", "MR_steps_{K}", "ORR_{K}", "ORR_steps_{K}")
VR_KEYS = ("VR", "VR_curvature", "VR_acceleration", "VR_speed")
PER_HISTORY = (*VR_KEYS, "VR_unattacked", "fit_error", "deviation_mean", "deviation_max", "within_eps")
REALISM_COLUMNS = (
    *PER_HISTORY,
    "VR_candidates",
    "reversing",
    *(f"similarity/{name}" for name in SIMILARITIES),
)
SIMILARITY_COLUMNS = tuple(f"similarity/{name}" for name in SIMILARITIES) + tuple(
    f"similarity_undefined/{name}" for name in SIMILARITIES
)
ALL_SCENES_COLUMNS = tuple(f"all_scenes/{m}_{{K}}" for m in ("minADE", "minFDE", "MR", "ORR"))
COUNT_COLUMNS = (
    "scenes",
    "attacked",
    "changed",
    *(f"skipped/{r}" for r in SKIP_REASONS),
    "candidates",
    "agents",
    "seconds",
)
PLANNING_COLUMNS = (
    "PI-ADE_{K}",
    "PI-FDE_{K}",
    "PI-MR_{K}",
    "PI-ORR_{K}",
    "benign/PI-ADE_{K}",
    "PI_sensitivity_{K}",
    "PI_effective_agents_{K}",
    "PI_agents",
    "no_ego",
    "delta_sensitivity",
    "delta_sensitivity_abs",
    "delta_sensitivity_scenes",
    "delta_sensitivity_agents",
)
PERCENT_PREFIXES = ("MR", "ORR", "VR", "within_eps", "PI-MR", "PI-ORR")
COUNT_PREFIXES = ("skipped/", "similarity_undefined/")


def evaluate_attacks(
    predictor: nn.Module,
    dataloader: Iterable[SceneBatch],
    attacks: Mapping[str, Attack],
    num_samples: int,
    max_batches: int | None = None,
    figures: int = 0,
    figure_dir: Path | None = None,
    tb_logger=None,
    progress: bool = True,
    *,
    progress_interval_s: float = 300.0,
    seed: int = 0,
    figure_scenes: int = 4,
    bounds: PhysicalBounds | None = None,
    realism: Mapping | None = None,
    records: dict[str, dict[str, list]] | None = None,
    pi_offset: float | None = None,
    score_draws: int = 1,
) -> dict[str, dict[str, float]]:
    """Per attack name, the flat metrics of the module docstring, over the first `max_batches` batches.

    `score_draws` = D > 1 scores each prediction under D independent latent draws (D forwards of K
    samples each, seeds `prediction_seed(seed, i, d)`; draw 0 is the single-draw seed) and averages every
    prediction metric over them: the expected best-of-K error, with less sampling noise than one draw.
    The attacks are unchanged, and the realism metrics do not depend on the draws.

    `records` (a dict, filled per attack name; single-frame attacks): one row per attacked scene with its
    scene name, frame, scored-agent count `agents` and the sums of the per-agent metrics over those
    agents, attacked (`minADE_K`, ...) and benign (`benign/minADE_K`, ...), for confidence intervals by
    a bootstrap over scenes (`trainers.bootstrap`). Their agent-weighted means are the table's values.

    `figures` PNGs per attack (first batches with an attacked scene, up to `figure_scenes` scenes each)
    go to `figure_dir` and, like the metrics, to `tb_logger` (a Lightning TensorBoardLogger or a
    SummaryWriter). `bounds` / `realism` (tol, iterations, factor) configure the violation rate.
    `pi_offset` = c weighs the PI metrics by 1 + c S_i instead of S_i (`planning.cost.agent_weights`).
    """
    if figures and figure_dir is None and tb_logger is None:
        raise ValueError("figures > 0 needs a figure_dir or a tb_logger")
    if score_draws < 1:
        raise ValueError(f"score_draws (eval.score_draws) must be >= 1, got {score_draws}")
    writer = getattr(tb_logger, "experiment", tb_logger)
    bounds = bounds or PhysicalBounds()
    device = _device(predictor)
    floors: dict = {}  # the unattacked histories' violations, shared by the attacks (same agents)
    tallies = {
        name: _Tally(
            num_samples, bounds, dict(realism or {}), device, getattr(attack, "eps", None), floors, pi_offset
        )
        for name, attack in attacks.items()
    }
    seconds = dict.fromkeys(attacks, 0.0)
    made = dict.fromkeys(attacks, 0)
    total = len(dataloader) if hasattr(dataloader, "__len__") else None
    if max_batches is not None:
        total = max_batches if total is None else min(total, max_batches)
    # batches outer, attacks inner: each batch is loaded once, its benign predictions are made once per
    # window layout, and the attacks' adversary fits of that batch are shared (`advdo.scenes`)
    bar = _bar(progress, ", ".join(attacks), total, progress_interval_s)
    with _eval_mode(predictor), bar as advance:
        for i, batch in enumerate(dataloader):
            if total is not None and i >= total:
                break
            batch = batch.to(device)
            benign_cache: dict[int, Tensor] = {}
            floors.clear()  # the previous batch's floors are not needed again
            for name, attack in attacks.items():
                start = time.perf_counter()
                frames = getattr(attack, "num_frames", 1)
                if frames > 1 and batch.hist_len < frames + 1:
                    raise ValueError(
                        f"attack {name!r} has num_frames={frames}: batches need >= {frames + 1} history "
                        f"steps (H + num_frames - 1), got {batch.hist_len}"
                    )
                result = attack(predictor, batch)
                same_rows = len(result.scene_index) == batch.batch_size and bool(
                    (result.scene_index == torch.arange(batch.batch_size, device=device)).all()
                )
                clean = batch if same_rows else batch.index(result.scene_index)
                clean_in = consecutive_windows(clean, frames) if frames > 1 else clean
                adv_in = consecutive_windows(result.batch, frames) if frames > 1 else result.batch
                if same_rows and frames in benign_cache:
                    benign = benign_cache[frames]
                else:
                    benign = _predict(predictor, clean_in, num_samples, seed, i, score_draws)
                    if same_rows:
                        benign_cache[frames] = benign
                adv = _predict(predictor, adv_in, num_samples, seed, i, score_draws)
                tallies[name].update(clean, result, benign, adv, frames, batch.batch_size, i)
                if records is not None and frames == 1:
                    scene_records(records.setdefault(name, {}), clean, result, benign, adv, num_samples)
                if made[name] < figures and bool(result.attacked.any()):
                    _figure(
                        name,
                        made[name],
                        clean,
                        result,
                        benign,
                        adv,
                        frames,
                        figure_scenes,
                        figure_dir,
                        writer,
                    )
                    made[name] += 1
                seconds[name] += time.perf_counter() - start
            advance()
    results = {}
    for name, tally in tallies.items():
        out = tally.compute()
        out["seconds"] = seconds[name]
        out["scenes_per_s"] = out["scenes"] / max(out["seconds"], 1e-9)
        results[name] = out
        print(summary_line(name, out, num_samples))
        if writer is not None:
            for key, value in out.items():
                writer.add_scalar(f"robustness/{name}/{key}", value, 0)
    return results


def scene_records(
    out: dict[str, list], clean: SceneBatch, result: AttackResult, benign: Tensor, adv: Tensor, k: int
) -> None:
    """Append one row per attacked scene of `result` to `out` (evaluate_attacks' `records`)."""
    rows = result.attacked.nonzero().flatten()
    if not len(rows):
        return
    scored = (clean.pred_mask & result.attacked[:, None]).to(torch.float64)
    sums: dict[str, Tensor] = {"agents": scored.sum(-1)}
    for prefix, samples, batch in (("", adv, result.batch), ("benign/", benign, clean)):
        values = per_agent_errors(samples, batch)
        if batch.maps is not None:
            values.update(per_agent_offroad(samples, batch))
        for metric, value in values.items():
            sums[f"{prefix}{metric}_{k}"] = (value.to(torch.float64) * scored).sum(-1)
    names = result.batch.scene_name
    frame = result.batch.frame
    idx = rows.tolist()
    out.setdefault("scene", []).extend(names[i] if names else str(i) for i in idx)
    out.setdefault("frame", []).extend(frame[rows].tolist() if frame is not None else [-1] * len(idx))
    for key, value in sums.items():
        out.setdefault(key, []).extend(value[rows].tolist())


@contextlib.contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    modes = [(m, m.training) for m in module.modules()]
    module.eval()
    try:
        yield
    finally:
        for m, mode in modes:
            m.training = mode


@contextlib.contextmanager
def _bar(
    enabled: bool, description: str, total: int | None, interval_s: float
) -> Iterator[Callable[[], None]]:
    """A callable to advance after every batch: a Rich bar on a terminal; log lines every `interval_s`
    seconds otherwise (nohup, a scheduler, the grid's job.log), where a bar draws nothing useful."""
    if not enabled:
        yield lambda: None
        return
    if without_terminal():
        yield LogLines(f"evaluation ({description})", total, interval_s).advance
        return
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns) as bar:
        task = bar.add_task(description, total=total)
        yield lambda: bar.advance(task)


def prediction_seed(seed: int, batch_index: int, draw: int = 0) -> int:
    """The seed of batch `batch_index`'s scored predictions (latent draw `draw`): a derived 63-bit seed,
    so that no attack's own small integer seed (`attack_mode(predictor, seed)`) ever equals it."""
    if draw == 0:
        return derive_seed(seed, PREDICTIONS, batch_index)
    return derive_seed(seed, PREDICTIONS, batch_index, draw)


def _predict(
    predictor: nn.Module, batch: SceneBatch, k: int, seed: int, batch_index: int, draws: int
) -> Tensor:
    """Samples [B, N, K, T, 2] of one latent draw, or [B, N, D, K, T, 2] of D draws."""
    out = []
    with isolate_rng(), torch.no_grad():
        for draw in range(draws):
            torch.manual_seed(prediction_seed(seed, batch_index, draw))
            out.append(predictor(batch, num_samples=k).samples)
    return out[0] if draws == 1 else torch.stack(out, dim=2)


def _device(predictor: nn.Module) -> torch.device:
    for tensor in (*predictor.parameters(), *predictor.buffers()):
        return tensor.device
    return torch.device("cpu")


class _Tally:
    """Running sums of one attack's metrics over batches."""

    def __init__(
        self,
        k: int,
        bounds: PhysicalBounds,
        realism: dict,
        device: torch.device,
        eps: float | None = None,
        floors: dict | None = None,
        pi_offset: float | None = None,
    ) -> None:
        self.k, self.bounds, self.realism, self.eps = k, bounds, realism, eps
        self.pi_offset = pi_offset  # None: PI weights S_i; c: 1 + c S_i
        # the unattacked histories' violations, shared by the attacks of one evaluation (same agents)
        self.floors = {} if floors is None else floors
        self.metrics = {group: TrajectoryMetrics(k).to(device) for group in GROUPS}
        self.planning = {group: PlanningAwareMetrics(k).to(device) for group in ("", "benign/")}
        # reversing is counted only for attacks with a dense rollout (their diagnostics have min_speed)
        self.sums: dict[str, float] = {key: 0.0 for key in COUNT_KEYS if key != "reversing"}
        self.sums.update({f"skipped/{r}": 0.0 for r in SKIP_REASONS})
        self.histories = 0

    def update(
        self,
        clean: SceneBatch,
        result: AttackResult,
        benign: Tensor,
        adv: Tensor,
        frames: int,
        scenes: int,
        batch_index: int = 0,
    ) -> None:
        """clean: the input rows of result.batch; benign / adv: samples on the (windowed) clean / adv rows."""
        out = result.batch
        n = out.num_agents
        attacked = result.attacked
        onehot = (torch.arange(n, device=out.device)[None] == result.adv_index[:, None]) & attacked[:, None]
        masks = {"": attacked[:, None].expand(-1, n), "motion/": onehot}
        masks["interaction/"] = masks[""] & ~onehot
        windowed = consecutive_windows(out, frames) if frames > 1 else out
        clean_windowed = consecutive_windows(clean, frames) if frames > 1 else clean
        for group, mask in masks.items():
            mask = mask.repeat(frames, 1)
            self.metrics[group].update(adv, windowed, mask)
            self.metrics[f"benign/{group}"].update(benign, clean_windowed, mask)
        self.metrics["all_scenes/"].update(adv, windowed)
        scored = out.pred_mask
        self.sums["scenes"] += scenes
        self.sums["rows"] += len(attacked)
        self.sums["attacked"] += int(attacked.sum())
        self.sums["agents"] += int((scored & masks[""]).sum()) * frames
        self.sums["motion/agents"] += int((scored & masks["motion/"]).sum()) * frames
        self.sums["interaction/agents"] += int((scored & masks["interaction/"]).sum()) * frames
        for reason, count in result.skipped.items():
            self._add(f"skipped/{reason}", count)
        diagnostics = result.diagnostics
        if "candidates" in diagnostics:  # per input scene: count each scene once (agent=each repeats rows)
            first = torch.ones_like(result.scene_index, dtype=torch.bool)
            first[1:] = result.scene_index[1:] != result.scene_index[:-1]
            self._add("candidates", float(diagnostics["candidates"][first].sum()))
            self._add("unfit_candidates", float(diagnostics["unfit_candidates"][first].sum()))
        if attacked.any():
            self._realism(clean, result, batch_index)
            if frames == 1:
                self._planning(clean, result, benign, adv)

    def _planning(self, clean: SceneBatch, result: AttackResult, benign: Tensor, adv: Tensor) -> None:
        """PI metrics of the attacked scenes with an ego (`planning.ego`), their benign counterparts, and
        ΔSensitivity of the adversary (`planning.cost.aggregated_sensitivity`)."""
        out, attacked = result.batch, result.attacked
        ego = select_ego(clean, result.adv_index)
        has_ego = attacked & (ego >= 0)
        self._add("no_ego", float((attacked & (ego < 0)).sum()))
        n = out.num_agents
        agents = torch.arange(n, device=out.device)[None]
        enter = out.pred_mask & has_ego[:, None] & (agents != ego[:, None])
        rows = torch.arange(len(ego), device=out.device)
        plan = clean.fut[rows, ego.clamp(min=0)]  # the ego's ground-truth future
        # one weight per agent from the ground-truth futures (their analysis.py), shared by both rows
        weight = agent_weights(plan, clean.fut, clean.fut_mask, enter, offset=self.pi_offset)
        self.planning[""].update(adv, out, weight, enter)
        self.planning["benign/"].update(benign, clean, weight, enter)
        h = clean.hist_len
        if h not in PREDICTIVE_COLLISION_WEIGHT:
            return  # no learned weight for this horizon (e.g. ETH/UCY's 8 steps)
        idx = attacked.nonzero().flatten()
        adv_index = result.adv_index[idx]
        others = clean.hist[idx]  # [M, N, H, 2]
        valid = clean.agent_mask[idx] & clean.hist_mask[idx].all(-1) & (agents != adv_index[:, None])
        orig = clean.hist[idx, adv_index]
        nearby = nearby_agents(orig, others, valid)  # fixed from the original history: the same agents
        counted = nearby.any(-1)
        delta = aggregated_sensitivity(out.hist[idx, adv_index], others, nearby) - aggregated_sensitivity(
            orig, others, nearby
        )
        self._add("delta_sensitivity", float(delta[counted].sum()))
        self._add("delta_sensitivity_abs", float(delta[counted].abs().sum()))
        self._add("delta_sensitivity_scenes", float(counted.sum()))
        self._add("delta_sensitivity_agents", float(nearby.sum()))

    def _realism(self, clean: SceneBatch, result: AttackResult, batch_index: int) -> None:
        rows = result.attacked.nonzero().flatten()
        agents = result.adv_index[rows]
        orig = clean.hist[rows, agents]  # [M, H, 2]
        mask = clean.hist_mask[rows, agents]
        adv = result.batch.hist[rows, agents]
        changed = ((adv - orig).norm(dim=-1) * mask).amax(-1) > 0  # [M]
        kwargs = {"bounds": self.bounds, **self.realism}
        key = (batch_index, clean.hist_len, tuple(result.scene_index[rows].tolist()), tuple(agents.tolist()))
        if key not in self.floors:
            self.floors[key] = violation_rate(orig, mask, clean.dt, **kwargs)
        floor = self.floors[key]
        names = ("violation", "curvature_violation", "acceleration_violation", "speed_violation")
        violated = {name: floor[name].clone() for name in names}
        if changed.any():
            moved = violation_rate(adv[changed], mask[changed], clean.dt, **kwargs)
            for name in names:
                violated[name][changed] = moved[name]
        for key, name in zip(VR_KEYS, names, strict=True):
            self._add(key, float(violated[name].sum()))
        self._add("VR_unattacked", float(floor["violation"].sum()))
        diagnostics = result.diagnostics
        if "fit_error" in diagnostics:
            self._add("fit_error", float(diagnostics["fit_error"][rows].sum()))
        if "dense_deviation_max" in diagnostics and self.eps is not None:
            inside = diagnostics["dense_deviation_max"][rows] <= self.eps + 1e-6
            self._add("within_eps", float(inside.sum()))
        if "min_speed" in diagnostics:
            self._add("reversing", float((diagnostics["min_speed"][rows] < 0).sum()))
        mean_dev, max_dev = history_deviation(orig, adv, mask)
        self._add("deviation_mean", float(mean_dev.sum()))
        self._add("deviation_max", float(max_dev.sum()))
        with np.errstate(invalid="ignore", divide="ignore"):  # undefined measures are counted below
            similarity = curve_similarity(orig, adv, mask)
        for name, values in similarity.items():
            defined = np.isfinite(values)  # NaN or inf: the measure failed on this curve
            self._add(f"similarity/{name}", float(values[defined].sum()))
            self._add(f"similarity/{name}#count", float(defined.sum()))
            self._add(f"similarity_undefined/{name}", float((~defined).sum()))
        self.sums["changed"] += int(changed.sum())
        self.histories += len(rows)

    def _add(self, key: str, value: float) -> None:
        self.sums[key] = self.sums.get(key, 0.0) + value

    def compute(self) -> dict[str, float]:
        k = self.k
        out: dict[str, float] = {}
        for group, metric in self.metrics.items():
            out.update({f"{group}{name}": float(v) for name, v in metric.compute().items()})
        for group, metric in self.planning.items():
            out.update({f"{group}{name}": float(v) for name, v in metric.compute().items()})
        scenes = self.sums.get("delta_sensitivity_scenes", 0.0)
        if scenes:
            out["delta_sensitivity"] = self.sums["delta_sensitivity"] / scenes
            out["delta_sensitivity_abs"] = self.sums["delta_sensitivity_abs"] / scenes
        for kind in ("minADE", "minFDE"):
            key = f"{kind}_{k}"
            if key in out and out[f"benign/{key}"] > 0:
                out[f"{key}_change"] = out[key] / out[f"benign/{key}"] - 1
        if self.histories:
            for key in PER_HISTORY:
                if key in self.sums:
                    out[key] = self.sums[key] / self.histories
            for name in SIMILARITIES:
                count = self.sums[f"similarity/{name}#count"]
                if count:
                    out[f"similarity/{name}"] = self.sums[f"similarity/{name}"] / count
        out.update({key: value for key, value in self.sums.items() if key in COUNT_KEYS})
        out.update({key: value for key, value in self.sums.items() if key.startswith("skipped/")})
        out.update({k: v for k, v in self.sums.items() if k.startswith("similarity_undefined/")})
        if self.sums.get("candidates"):
            out["VR_candidates"] = self.sums["unfit_candidates"] / self.sums["candidates"]
        return out


def _figure(
    name: str,
    index: int,
    clean: SceneBatch,
    result: AttackResult,
    benign: Tensor,
    adv: Tensor,
    frames: int,
    scenes: int,
    figure_dir: Path | None,
    writer,
) -> None:
    """Attacked scenes: map, histories (adversarial in purple, original dashed), ground truth, benign
    (red) and adversarial (orange) predictions; for L_p > 1 the last window's predictions."""
    rows = result.attacked.nonzero().flatten()[:scenes]
    last = slice((frames - 1) * clean.batch_size, frames * clean.batch_size)
    if benign.dim() == 6:  # several latent draws: plot the first
        benign, adv = benign[:, :, 0], adv[:, :, 0]
    fig = plot_scenes(
        clean.index(rows),
        benign[last][rows],
        scenes,
        adv_samples=adv[last][rows],
        adv_batch=result.batch.index(rows),
        adv_index=result.adv_index[rows],
        title=f"{name}: benign (red) vs adversarial (orange) predictions, adversarial history (purple)",
    )
    if figure_dir is not None:
        Path(figure_dir).mkdir(parents=True, exist_ok=True)
        fig.savefig(Path(figure_dir) / f"{name}_{index}.png", dpi=100)
    if writer is not None:
        writer.add_figure(f"robustness/{name}", fig, global_step=index, close=False)
    plt.close(fig)


def _samples_k(results: Mapping[str, Mapping[str, float]]) -> int | None:
    for metrics in results.values():
        for key in metrics:
            found = re.fullmatch(r"minADE_(\d+)", key)
            if found:
                return int(found.group(1))
    return None


def format_value(key: str, value: float | None) -> str:
    """Rates (MR, ORR, VR and their variants) in percent, counts as integers, the rest to 3 decimals."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    base = key.rsplit("/", 1)[-1]
    if base.startswith(PERCENT_PREFIXES) or base.endswith("_change"):
        return f"{100 * value:.1f} %"
    if key in COUNT_KEYS or key.startswith(COUNT_PREFIXES) or base == "PI_agents":
        return f"{int(round(value))}"
    return f"{value:.3f}"


def format_table(results: Mapping[str, Mapping[str, float]], columns: Iterable[str] = TABLE1_COLUMNS) -> str:
    """Markdown table, one row per attack; "{K}" in a column name is the number of samples.

    Columns that no attack has (e.g. ORR without maps) are left out; a missing value is "-".
    """
    k = _samples_k(results)
    keys = []
    for column in columns:
        if "{K}" in column and k is None:
            raise ValueError(f"column {column!r} needs minADE_<K> in the results to know K")
        key = column.replace("{K}", str(k))
        if any(key in metrics for metrics in results.values()):
            keys.append(key)
    lines = ["| attack | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, metrics in results.items():
        cells = [format_value(key, metrics.get(key)) for key in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


REPORT_TABLES = (
    ("Attacked scenes (the paper's Table 1 columns)", TABLE1_COLUMNS),
    ("Change over the benign predictions of the same agents", CHANGE_COLUMNS),
    ("Motion (adversarial agent) and Interaction (other scored agents)", SPLIT_COLUMNS),
    ("Miss and off-road rates: devkit definitions and the AdvDO authors' per-step variants", STEPS_COLUMNS),
    ("Realism of the adversarial histories", REALISM_COLUMNS),
    ("Curve similarity to the original history, and where it was undefined", SIMILARITY_COLUMNS),
    ("Planning-aware metrics (docs/planning_metrics.md) and ΔSensitivity", PLANNING_COLUMNS),
    ("Whole split (skipped scenes included, unchanged)", ALL_SCENES_COLUMNS),
    ("Scenes", COUNT_COLUMNS),
)


def report(results: Mapping[str, Mapping[str, float]], title: str, notes: Iterable[str] = ()) -> str:
    """robustness.md: a title, notes (one bullet each) and the tables of REPORT_TABLES."""
    parts = [f"# {title}", ""]
    parts += [f"- {note}" for note in notes]
    for heading, columns in REPORT_TABLES:
        parts += ["", f"## {heading}", "", format_table(results, columns)]
    return "\n".join(parts) + "\n"


def summary_line(name: str, metrics: Mapping[str, float], k: int) -> str:
    """One console line per attack."""
    parts = [f"{name}:"]
    for key in (f"minADE_{k}", f"minFDE_{k}", f"MR_{k}", f"ORR_{k}"):
        if key in metrics:
            parts.append(f"{key} {format_value(key, metrics[key])}")
    change = f"minADE_{k}_change"
    if change in metrics:
        parts.append(f"(ADE {format_value(change, metrics[change])} vs benign)")
    for key in (f"motion/minADE_{k}", f"interaction/minADE_{k}", "VR", "VR_unattacked"):
        if key in metrics:
            parts.append(f"{key} {format_value(key, metrics[key])}")
    parts.append(
        f"| {int(metrics['attacked'])}/{int(metrics['scenes'])} scenes attacked, {metrics['seconds']:.1f} s"
    )
    return " ".join(parts)
