"""Zhang et al. 2022's position-offset search (`search`) and the paper's search* (`search_star`).

`Search(bounds="stats" | "physical")(predictor, batch) -> AttackResult`. The adversary is chosen by the
same rule and from the same candidates as AdvDO's (`advdo.scenes`), so the rows of a robustness table
score the same agents. search* (`bounds="physical"`) checks exactly the hard bounds AdvDO is held to
(`PhysicalBounds`: acceleration, curvature, speed), at the data rate; AdvDO's optional soft terms
(`attack.dyn_terms`) have no counterpart here, which is why they are off by default.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from advdo.bounds import DatasetBounds, PhysicalBounds, physical_violated
from advdo.dynamics import wrap_angle
from advdo.fit_cache import FitCache
from advdo.losses import KINDS, TARGETS, l_obj
from advdo.scenes import (
    AGENT_CHOICES,
    ITERATES,
    AttackResult,
    AttackScenes,
    attack_mode,
    check_choice,
    objectives,
    physical_bounds,
    run_on_attacked,
)
from data.batch import SceneBatch


def heading_follow(orig: Tensor, new: Tensor, heading: Tensor, min_step: float = 0.05) -> Tensor:
    """Rotate the annotated heading [B, H] by the change of the motion direction between two tracks [B, H, 2].

    Identity when the track is unchanged; steps with (near-)zero original displacement keep their heading.
    The direction at step t is that of p[t] - p[t-1] (step 0 uses p[1] - p[0]).
    """

    def direction(p: Tensor) -> tuple[Tensor, Tensor]:
        d = p[:, 1:] - p[:, :-1]
        d = torch.cat([d[:, :1], d], dim=1)
        ok = d.norm(dim=-1) > min_step
        safe = torch.where(ok[..., None], d, torch.ones_like(d))
        return torch.atan2(safe[..., 1], safe[..., 0]), ok

    a0, ok0 = direction(orig)
    a1, ok1 = direction(new)
    turn = torch.where(ok0 & ok1, wrap_angle(a1 - a0), torch.zeros_like(a0))
    return heading + turn


class Search:
    """Zhang et al. 2022 position-offset search; `bounds="stats"` (search) or `"physical"` (search_star).

    Offsets of the adversarial agent's observed points, each capped at `max_offset` metres (L2), are
    moved by `step_size` * sign(gradient) for `steps` steps; after every step the whole perturbation is
    shrunk in `shrink` (1 %) decrements until the agent's track (history ++ future, at the data rate)
    satisfies the bounds: dataset statistics (speed, lon/lat acceleration and jerk) for `stats`, the hard
    physical bounds (acceleration, curvature, not heading change, and speed) for `physical`. Only the
    finite-difference terms that involve a history point are checked: terms wholly in the future cannot
    change, and on real tracks they often exceed the data-rate physical bounds (annotation noise), which
    would block the search for most agents. The heading follows the perturbed motion direction
    (unchanged input -> unchanged heading). `fixed_current` keeps the current position and heading (the
    like-for-like comparison with Opt-end, which fixes the current state).
    """

    def __init__(
        self,
        bounds: str = "stats",
        steps: int = 30,
        step_size: float = 0.05,
        max_offset: float = 1.0,
        shrink: float = 0.01,
        target: str = "all",
        kind: str = "ade",
        agent: str = "closest",
        min_speed: float = 1.0,
        num_samples: int | None = None,
        stats: DatasetBounds | str | Path | None = None,
        physical: PhysicalBounds | Mapping | None = None,
        iterate: str = "best",
        fixed_current: bool = False,
        seed: int = 0,
        fit_cache: FitCache | None = None,
    ) -> None:
        check_choice("bounds", bounds, ("stats", "physical"))
        check_choice("iterate", iterate, ITERATES)
        check_choice("target", target, TARGETS)
        check_choice("kind", kind, KINDS)
        check_choice("agent", agent, AGENT_CHOICES)
        if steps < 0:
            raise ValueError(f"attack.steps must be >= 0, got {steps}")
        if step_size <= 0 or max_offset <= 0:
            raise ValueError(
                f"attack.step_size and attack.max_offset must be positive, got {step_size}, {max_offset}"
            )
        if not 0 < shrink <= 1:
            raise ValueError(f"attack.shrink must be in (0, 1], got {shrink}")
        if isinstance(stats, str | Path):
            stats = DatasetBounds.load(stats)
        if bounds == "stats" and stats is None:
            raise ValueError(
                "attack.bounds=stats needs dataset-statistics bounds: pass attack.stats (a JSON path "
                "written by advdo.bounds.DatasetBounds.load_or_compute on the training split)"
            )
        self.bounds, self.stats = bounds, stats
        self.physical = physical_bounds(physical)
        self.steps, self.step_size, self.max_offset, self.shrink = steps, step_size, max_offset, shrink
        self.target, self.kind, self.agent, self.min_speed = target, kind, agent, min_speed
        self.num_samples, self.iterate, self.seed = num_samples, iterate, seed
        self.fixed_current = fixed_current
        self.fit_cache = fit_cache  # stage-1 fits across epochs (adversarial training; advdo.fit_cache)

    def follow(self, orig: Tensor, hist: Tensor, heading: Tensor) -> Tensor:
        """The perturbed history's heading; with `fixed_current` the current one stays annotated."""
        out = heading_follow(orig, hist, heading)
        if self.fixed_current:
            out = torch.cat([out[:, :-1], heading[:, -1:]], dim=1)
        return out

    def violated(self, track: Tensor, mask: Tensor, dt: float) -> Tensor:
        if self.bounds == "stats":
            return self.stats.violated(track, mask, dt)
        return physical_violated(track, mask, dt, self.physical)

    def checked_track(self, scenes: AttackScenes) -> tuple[Tensor, Tensor]:
        """The adversarial agent's track up to the last step of a bound term that involves a history point
        (jerk spans 4 points, the physical controls 3)."""
        end = scenes.adv_hist.shape[1] + (3 if self.bounds == "stats" else 2)
        return scenes.adv_track[:, :end], scenes.adv_track_mask[:, :end]

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        with attack_mode(predictor, self.seed):
            scenes = AttackScenes(
                batch, self.agent, self.min_speed, self.seed, 1, self.physical, fit_cache=self.fit_cache
            )
            return run_on_attacked(predictor, scenes, self._run)

    def _constrain(self, scenes: AttackScenes, delta: Tensor, dt: float) -> Tensor:
        """Largest scale s in {1, 1 - shrink, ..., 0} per scene whose perturbed track holds the bounds."""
        scales = torch.arange(1.0, -1e-9, -self.shrink, device=delta.device, dtype=delta.dtype)
        scales = torch.cat([scales[scales > 0], scales.new_zeros(1)])  # [S], ends with 0
        h = delta.shape[1]
        checked, checked_mask = self.checked_track(scenes)
        track = checked[:, None].expand(-1, len(scales), -1, -1).clone()  # [B', S, L, 2]
        track[:, :, :h] = track[:, :, :h] + scales[None, :, None, None] * delta[:, None]
        mask = checked_mask[:, None].expand(-1, len(scales), -1)
        ok = ~self.violated(track, mask, dt)  # [B', S]
        ok[:, -1] = True
        first = torch.argmax(ok.to(torch.int8), dim=1)  # first (largest) scale that holds
        return scales[first]

    def _run(self, predictor: nn.Module, scenes: AttackScenes) -> AttackResult:
        batch = scenes.batch
        k = self.num_samples or getattr(predictor, "default_num_samples", 5)
        targets = scenes.targets(self.target)
        orig, mask = scenes.adv_hist, scenes.adv_mask
        movable = mask.clone()
        if self.fixed_current:
            movable[:, -1] = False
        obs = (movable & scenes.attacked[:, None])[..., None]

        def evaluate(delta: Tensor) -> tuple[Tensor, Tensor]:
            hist = orig + delta
            heading = self.follow(orig, hist, scenes.adv_heading)
            wb = scenes.with_adversary(hist, heading)
            obj = l_obj(predictor(wb, num_samples=k).samples, wb.fut, wb.fut_mask, targets, self.kind)
            return -obj, obj

        infeasible = self.violated(*self.checked_track(scenes), batch.dt) & scenes.attacked
        # candidate i is the perturbation after i steps; candidate 0 (no offset) is the input itself
        keep_best = self.iterate == "best"
        delta = torch.zeros_like(orig)
        best_delta, best_step = delta, torch.zeros_like(scenes.adv_index)
        scored: list[Tensor] = []  # l_obj of each scored iterate
        for i in range(self.steps + 1):
            final = i == self.steps
            if final and not keep_best and self.steps > 0:
                break
            d = delta.detach().requires_grad_(not final)
            with torch.enable_grad() if not final else torch.no_grad():
                loss, obj = evaluate(d)
            scored.append(obj.detach())
            if i == 0:
                best_loss, best_obj = loss.detach(), obj.detach()
            if keep_best:
                with torch.no_grad():
                    better = (loss < best_loss) & scenes.attacked
                    best_loss = torch.where(better, loss, best_loss)
                    best_obj = torch.where(better, obj, best_obj)
                    best_delta = torch.where(better[:, None, None], delta, best_delta)
                    best_step = torch.where(better, torch.full_like(best_step, i), best_step)
            if final:
                break
            (grad,) = torch.autograd.grad(loss.sum(), d)
            with torch.no_grad():
                delta = torch.where(obs, delta - self.step_size * torch.sign(grad), torch.zeros_like(delta))
                norm = delta.norm(dim=-1, keepdim=True)
                delta = delta * torch.clamp(self.max_offset / norm.clamp(min=1e-12), max=1.0)
                delta = delta * self._constrain(scenes, delta, batch.dt)[:, None, None]
        if not keep_best and self.steps > 0:  # the final iterate, unscored
            best_delta = delta
            moved = (delta != 0).any(-1).any(-1)
            best_step = torch.where(moved, torch.full_like(best_step, self.steps), best_step)
        changed = best_step > 0
        adv_hist = orig + best_delta
        adv_heading = torch.where(
            changed[:, None], self.follow(orig, adv_hist, scenes.adv_heading), scenes.adv_heading
        )
        mean_dev, max_dev = scenes.deviation(adv_hist)
        return AttackResult(
            batch=scenes.output(adv_hist, adv_heading, changed),
            adv_index=torch.where(scenes.attacked, scenes.adv_index, torch.full_like(scenes.adv_index, -1)),
            attacked=scenes.attacked,
            scene_index=scenes.scene_index,
            diagnostics={
                **scenes.selection_diagnostics(),
                **(objectives(scored, scored[0], best_obj, best_loss) if keep_best else objectives(scored)),
                "best_step": best_step,
                "original_infeasible": infeasible,
                "deviation_mean": mean_dev,
                "deviation_max": max_dev,
            },
            skipped=scenes.skipped(),
        )
