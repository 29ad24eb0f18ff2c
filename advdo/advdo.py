"""AdvDO, Adversarial Dynamic Optimization (paper §4): `AdvDO(mode="opt_init" | "opt_end")(predictor, batch)`.

Stage 1 is the adversary's bounded dense fit (`advdo.reconstruct`, done once by `advdo.scenes`). Stage 2
runs PGD with sign steps on its dense controls, minimising

    -l_obj + alpha l_col + beta l_bh + gamma l_dyn                      (`advdo.losses`)

and after every step projects the controls onto the hard bounds (`PhysicalBounds.project_controls`:
acceleration, curvature, speed in [0, speed_max]) and, with `behaviour="tube"` (the default), onto the
eps-tube around the original dense path: the step is scaled down (in 1 % steps, the largest fraction
that holds is kept) until every dense position lies within eps metres of the fitted original.
`behaviour="soft"` keeps only the paper's soft l_bh, which under sign steps lets the path drift by
metres (docs/eval.md). Opt-init fixes the oldest dense state and integrates forward (the
current position moves); Opt-end fixes the current state and integrates backward.

What the model sees: the original observed history plus the change of the dense rollout at the
observation times (positions, and the heading rotated by the change of the bicycle heading). The fitted
rollout passes within `FIT_TOL` of the observations, so the adversarial history stays within that
distance of a trajectory inside the bounds (the violation rate's test), while the unperturbed controls
give back the input exactly (no fit residual, annotation noise neither amplified nor smoothed away), and
Opt-end's current position and heading are the annotated ones to the bit.

`num_frames` = L_p > 1 is the consecutive-frame attack (`advdo.scenes`): the dense adversarial trajectory
spans the whole long history; l_obj, l_col and l_bh are summed over the windows, l_dyn is taken once.

`iterate="best"` (evaluation, the default): candidates per scene are the unmodified input and every
iterate; the one with the lowest attack loss is kept, so 0 steps (or an attack that never helps) returns
the input batch exactly. `iterate="last"` (adversarial training, as in Madry et al.'s PGD training): the
final iterate for every attacked scene, nothing scored beyond the K gradient steps (K forwards, K
input-only backwards); diagnostics `objective_first` / `objective_last_scored` replace
`objective_benign` / `objective`. The whole batch goes through the predictor once per step; gradients
are taken w.r.t. the controls only (`advdo.scenes.attack_mode`).

For adaptive evaluation (`advdo.adaptive`): `random_start = [a, kappa]` starts PGD from the original
controls plus a uniform draw of those half-widths (m/s^2, 1/m), projected onto the bounds and the tube
(it is scored as the first iterate, so even a model without useful gradients meets a perturbed input);
`eot = E` averages l_obj over E predictor calls with fresh latent draws (expectation over
transformation) at every step. `steps = 0` with a random start (and `iterate="best"`) scores the random
start alone: one point of a gradient-free random search, kept where it beats the input.
`fixed_latents` (adversarial training's `deterministic_attack`) reseeds before every predictor call, so
every step sees the same latent draws: the objective becomes a deterministic function of the controls (a
deterministic path through the CVAE, as RobustTraj describes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from advdo.bounds import PhysicalBounds
from advdo.dynamics import rollout, rollout_backward
from advdo.fit_cache import FitCache
from advdo.losses import KINDS, TARGETS, check_dyn_terms, l_bh, l_col, l_dyn, l_obj
from advdo.reconstruct import with_rollout_change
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
from advdo.seeding import derive_seed
from data.batch import SceneBatch

MODES = ("opt_init", "opt_end")
BEHAVIOURS = ("tube", "soft")
TUBE_SCALES = 101  # scales 1, 0.99, ..., 0 tried by the eps-tube projection


class AdvDO:
    """Adversarial Dynamic Optimization (module docstring); all arguments are config keys of conf/attack."""

    def __init__(
        self,
        mode: str = "opt_init",
        steps: int = 30,
        acc_step: float = 0.1,
        curvature_step: float = 0.01,
        alpha: float = 0.3,
        beta: float = 0.1,
        gamma: float = 1.0,
        eps: float = 1.0,
        behaviour: str = "tube",
        dyn_terms: Sequence[str] = (),
        target: str = "all",
        kind: str = "ade",
        agent: str = "closest",
        min_speed: float = 1.0,
        num_frames: int = 1,
        num_samples: int | None = None,
        factor: int = 5,
        bounds: PhysicalBounds | Mapping | None = None,
        iterate: str = "best",
        seed: int = 0,
        random_start: Sequence[float] | None = None,
        eot: int = 1,
        fixed_latents: bool = False,
        fit_cache: FitCache | None = None,
    ) -> None:
        check_choice("mode", mode, MODES)
        check_choice("iterate", iterate, ITERATES)
        check_choice("target", target, TARGETS)
        check_choice("kind", kind, KINDS)
        check_choice("agent", agent, AGENT_CHOICES)
        check_choice("behaviour", behaviour, BEHAVIOURS)
        check_dyn_terms(dyn_terms)
        if steps < 0:
            raise ValueError(f"attack.steps must be >= 0, got {steps}")
        if eps <= 0:
            raise ValueError(f"attack.eps must be positive, got {eps}")
        if eot < 1:
            raise ValueError(f"attack.eot must be >= 1 (latent draws averaged per step), got {eot}")
        if random_start is not None and (len(random_start) != 2 or min(random_start) < 0):
            raise ValueError(
                f"attack.random_start must be null or [acceleration, curvature] half-widths >= 0, got "
                f"{random_start}"
            )
        if mode == "opt_end" and num_frames > 1:
            raise ValueError(
                "attack.mode=opt_end does not apply to consecutive frames (attack.num_frames > 1)"
            )
        self.mode, self.steps = mode, steps
        self.step_size = (acc_step, curvature_step)
        self.alpha, self.beta, self.gamma, self.eps = alpha, beta, gamma, eps
        self.behaviour, self.dyn_terms = behaviour, tuple(dyn_terms)
        self.target, self.kind, self.agent, self.min_speed = target, kind, agent, min_speed
        self.num_frames, self.num_samples, self.factor = num_frames, num_samples, factor
        self.bounds = physical_bounds(bounds)
        self.iterate, self.seed = iterate, seed
        self.random_start = None if random_start is None else tuple(float(r) for r in random_start)
        self.eot, self.fixed_latents = eot, fixed_latents
        self.fit_cache = fit_cache  # stage-1 fits across epochs (adversarial training; advdo.fit_cache)

    @property
    def backward(self) -> bool:
        return self.mode == "opt_end"

    def integrate(self, anchor: Tensor, controls: Tensor, dt: float) -> Tensor:
        """Dense states from the fixed anchor state: forward (opt_init) or backward (opt_end)."""
        return rollout_backward(anchor, controls, dt) if self.backward else rollout(anchor, controls, dt)

    def project(
        self, controls: Tensor, previous: Tensor, anchor: Tensor, dense_orig: Tensor, dt: float
    ) -> Tensor:
        """Controls after a step [B', L, 2] -> inside the hard bounds and (behaviour=tube) the eps-tube.

        The tube keeps the largest fraction s in {1, 0.99, ..., 0} of the step from `previous` (inside the
        tube) whose rollout stays within eps of the original dense path. Scaling the step, not the whole
        perturbation, lets the path slide along the border of the tube instead of being pulled back
        towards the original every step.
        """
        feasible = self.bounds.project_controls(controls, anchor[:, 3], dt, self.backward)
        if self.behaviour != "tube":
            return feasible
        scales = torch.linspace(1.0, 0.0, TUBE_SCALES, dtype=controls.dtype, device=controls.device)
        # convex combinations of two boxed controls stay boxed; the speed projection keeps them feasible
        cand = (
            previous[:, None] + scales[None, :, None, None] * (feasible - previous)[:, None]
        )  # [B', S, L, 2]
        speed = anchor[:, None, 3].expand(-1, TUBE_SCALES)
        cand = self.bounds.project_controls(cand, speed, dt, self.backward)
        states = self.integrate(anchor[:, None].expand(-1, TUBE_SCALES, -1), cand, dt)
        dev = (states[..., :2] - dense_orig[:, None]).norm(dim=-1).amax(-1)  # [B', S]
        inside = dev <= self.eps + 1e-6
        inside[:, -1] = True
        first = torch.argmax(inside.to(torch.int8), dim=1)  # largest fraction inside the tube
        return cand[torch.arange(len(cand), device=cand.device), first]

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        with attack_mode(predictor, self.seed):
            scenes = AttackScenes(
                batch,
                self.agent,
                self.min_speed,
                self.seed,
                self.num_frames,
                self.bounds,
                self.factor,
                self.fit_cache,
            )
            return run_on_attacked(predictor, scenes, self._run)

    def observed(self, scenes: AttackScenes, states: Tensor, reference: Tensor) -> tuple[Tensor, Tensor]:
        """Model input of the adversary for dense states [B', J, 4]: the original observed history and
        heading plus the change of the rollout from `reference` at the observation times (module
        docstring)."""
        return with_rollout_change(scenes.adv_hist, scenes.adv_heading, states, reference, self.factor)

    def _predict(self, predictor: nn.Module, batch: SceneBatch, k: int, draw: int) -> Tensor:
        """Samples [B, N, K, T, 2]; with fixed_latents the same latent draws at every step (per draw)."""
        if self.fixed_latents:
            torch.manual_seed(derive_seed(self.seed, draw))
        return predictor(batch, num_samples=k).samples

    def _loss(
        self,
        predictor: nn.Module,
        scenes: AttackScenes,
        window_batch: SceneBatch,
        states: Tensor,
        reference: Tensor,
        controls: Tensor,
        dt: float,
        targets: Tensor,
        k: int,
    ) -> tuple[Tensor, Tensor]:
        """(attack loss to minimise [B'], l_obj [B']) for dense adversarial states [B', J, 4] and the
        rollout of the original controls, `reference` [B', J, 4]. With eot = E > 1, l_obj is the mean over
        E predictor calls, each with fresh latent draws (expectation over transformation)."""
        obj = (
            sum(
                scenes.per_scene(
                    l_obj(
                        self._predict(predictor, window_batch, k, draw),
                        window_batch.fut,
                        window_batch.fut_mask,
                        targets,
                        self.kind,
                    )
                )
                for draw in range(self.eot)
            )
            / self.eot
        )
        col = scenes.per_scene(
            l_col(scenes.adv_window_hist(window_batch), window_batch.hist, scenes.others_valid(window_batch))
        )
        f, h = self.factor, scenes.hist_len
        span = (h - 1) * f + 1
        dense_orig = reference[..., :2]
        bh = sum(
            l_bh(states[:, w * f : w * f + span, :2], dense_orig[:, w * f : w * f + span], self.eps)
            for w in range(scenes.num_frames)
        )
        loss = -obj + self.alpha * col + self.beta * bh
        if self.dyn_terms:
            loss = loss + self.gamma * l_dyn(states, controls, dt, self.bounds, self.dyn_terms)
        return torch.where(scenes.attacked, loss, torch.zeros_like(loss)), obj

    def _run(self, predictor: nn.Module, scenes: AttackScenes) -> AttackResult:
        k = self.num_samples or getattr(predictor, "default_num_samples", 5)
        dt = scenes.dense_dt
        orig_u, fitted = scenes.recon_controls, scenes.recon_states
        anchor = fitted[:, -1] if self.backward else fitted[:, 0]
        # The reference path is the original controls integrated exactly as the iterates are: at iterate 0
        # the difference is exactly zero, so neither the rollout change nor l_bh's gradient (a unit vector
        # at any nonzero difference) sees the float noise between the fit's and this rollout.
        with torch.no_grad():
            orig_states = self.integrate(anchor, orig_u, dt)
        dense_orig = orig_states[..., :2]
        targets = scenes.targets(self.target)
        keep_best = self.iterate == "best"
        if keep_best:  # candidate 0: the unmodified input, with the stage-1 fit as its dense path
            with torch.no_grad():
                best_loss, best_obj = self._loss(
                    predictor, scenes, scenes.base, orig_states, orig_states, orig_u, dt, targets, k
                )
            benign_obj = best_obj
        controls, best_u, best_states = orig_u, orig_u, orig_states
        best_step = torch.zeros_like(scenes.adv_index)
        step = controls.new_tensor(self.step_size)
        active = scenes.attacked[:, None, None]
        if self.random_start is not None:  # a uniform draw around the original, made feasible
            width = controls.new_tensor(self.random_start)
            noise = (2 * torch.rand(controls.shape, dtype=controls.dtype, device=controls.device) - 1) * width
            start = self.project(orig_u + noise, orig_u, anchor, dense_orig, dt)
            controls = torch.where(active, start, orig_u)
        scored: list[Tensor] = []  # l_obj of each scored iterate (iterate="last")
        # 0 steps: the input, unless a random start is to be scored (a gradient-free random-search point)
        iterates = self.steps + 1 if self.steps > 0 or (keep_best and self.random_start is not None) else 0
        for i in range(iterates):
            final = i == self.steps
            if final and not keep_best:
                break
            u = controls.detach().requires_grad_(not final)
            with torch.enable_grad() if not final else torch.no_grad():
                states = self.integrate(anchor, u, dt)
                window_batch = scenes.with_adversary(*self.observed(scenes, states, orig_states))
                loss, obj = self._loss(
                    predictor, scenes, window_batch, states, orig_states, u, dt, targets, k
                )
            if keep_best:
                with torch.no_grad():
                    better = (loss < best_loss) & scenes.attacked
                    best_loss = torch.where(better, loss, best_loss)
                    best_obj = torch.where(better, obj, best_obj)
                    best_step = torch.where(better, torch.full_like(best_step, i + 1), best_step)
                    best_u = torch.where(better[:, None, None], u, best_u)
                    best_states = torch.where(better[:, None, None], states, best_states)
            else:
                scored.append(obj.detach())
            if final:
                break
            (grad,) = torch.autograd.grad(loss.sum(), u)
            with torch.no_grad():
                update = torch.where(active, step * torch.sign(grad), torch.zeros_like(grad))
                controls = self.project(controls - update, controls, anchor, dense_orig, dt)
        if not keep_best and self.steps > 0:  # the final iterate, unscored
            best_u = controls
            with torch.no_grad():
                best_states = self.integrate(anchor, controls, dt)
            # candidate numbering as for `best`: 0 the input, 1 + i the iterate after i sign steps
            best_step = torch.where(scenes.attacked, torch.full_like(best_step, self.steps + 1), best_step)
        best_states, best_u = best_states.detach(), best_u.detach()
        changed = best_step > 0
        adv_hist, adv_heading = self.observed(scenes, best_states, orig_states)
        adv_hist = torch.where(changed[:, None, None], adv_hist, scenes.adv_hist)
        adv_heading = torch.where(changed[:, None], adv_heading, scenes.adv_heading)
        mean_dev, max_dev = scenes.deviation(adv_hist)
        dense_dev = (best_states[..., :2] - dense_orig).norm(dim=-1).amax(-1)
        return AttackResult(
            batch=scenes.output(adv_hist, adv_heading, changed),
            adv_index=torch.where(scenes.attacked, scenes.adv_index, torch.full_like(scenes.adv_index, -1)),
            attacked=scenes.attacked,
            scene_index=scenes.scene_index,
            diagnostics={
                **scenes.selection_diagnostics(),
                **(objectives(scored, benign_obj, best_obj, best_loss) if keep_best else objectives(scored)),
                "best_step": best_step,
                "fit_error": scenes.fit_error,
                "deviation_mean": mean_dev,
                "deviation_max": max_dev,
                "dense_deviation_max": torch.where(scenes.attacked, dense_dev, torch.zeros_like(dense_dev)),
                "min_speed": best_states[..., 3].amin(-1),
            },
            skipped=scenes.skipped(),
            dense_states=best_states,
            dense_controls=best_u,
            dense_dt=dt,
        )
