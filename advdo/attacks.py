"""Attacks on trajectory predictors: `attack(predictor, batch) -> AttackResult` (contract).

- `AdvDO(mode="opt_init" | "opt_end")`: stage 1 reconstructs the adversarial agent's dense history
  (`advdo.reconstruct`); stage 2 runs PGD with sign steps on its dense controls, projected onto the hard
  bounds, minimising  -l_obj + alpha l_col + beta l_bh + gamma l_dyn  (`advdo.losses`). Opt-init fixes the
  oldest dense state and integrates forward (the current position moves); Opt-end fixes the current
  state and integrates backward. `num_frames` = L_p > 1 is the consecutive-frame attack (below).
- `Search(bounds="stats" | "physical")`: Zhang et al.'s position-offset search (`search`) and the
  paper's corrected variant with physical bounds on curvature and acceleration (`search_star`).
- `NoAttack`: the benign row of a robustness table; picks the same adversarial agent, changes nothing.

Common behaviour:
- One adversarial agent per scene, chosen by `agent` (`select_adversary`). Scenes with fewer than 2
  scored agents or without an eligible agent are left unchanged, flagged in `AttackResult.attacked` and
  counted in `AttackResult.skipped`.
- `iterate="best"` (evaluation, the default): candidates per scene are the unmodified input and every
  iterate; the one with the lowest attack loss is kept, so 0 steps (or an attack that never helps)
  returns the input batch exactly (heading included). `iterate="last"` (adversarial training, as in
  Madry et al.'s PGD training): the final iterate is returned for every attacked scene and nothing is
  scored beyond the K gradient steps, so K steps cost K forwards + K input-only backwards; its
  diagnostics report the objective at the first and the last scored iterate (`objective_first`,
  `objective_last_scored`) instead of `objective_benign` / `objective`.
- The whole batch goes through the predictor once per step (one forward + one backward); gradients are
  taken with `torch.autograd.grad` w.r.t. the perturbation only while the predictor's parameters have
  requires_grad off, so parameter `.grad` is untouched. The predictor runs in eval mode; every module's
  train/eval mode, the parameters' requires_grad and the global RNG state are restored afterwards.
  The input batch is never written to.

Consecutive frames (`num_frames` = L_p): the input batch's history holds H + L_p - 1 steps (the L_p
windows' histories overlap) and its future the T steps after the last frame. Window w (0 = oldest) sees
history steps w .. w + H - 1 and, as its future, the next T steps of history ++ future. The dense
adversarial trajectory spans the whole long history; l_obj, l_col and l_bh are summed over the windows,
l_dyn is taken once over the whole trajectory. The data layer must provide such long-history batches
(masks as usual; `pred_mask` = the agents scored in every window).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from lightning.pytorch.utilities.seed import isolate_rng
from torch import Tensor, nn

from advdo.bounds import DatasetBounds, PhysicalBounds, physical_violated
from advdo.dynamics import rollout, rollout_backward, wrap_angle
from advdo.losses import KINDS, TARGETS, l_bh, l_col, l_dyn, l_obj, target_mask
from advdo.reconstruct import reconstruct, require_grad_mode
from data.batch import SceneBatch

AGENT_CHOICES = ("closest", "first", "random", "each")
MODES = ("opt_init", "opt_end")
ITERATES = ("best", "last")

# reasons a scene is not attacked (codes in AttackResult.diagnostics["skip_reason"])
ATTACKED, TOO_FEW_SCORED, NO_ELIGIBLE_AGENT = 0, 1, 2
SKIP_NAMES = {TOO_FEW_SCORED: "too_few_scored", NO_ELIGIBLE_AGENT: "no_eligible_agent"}


@dataclass(frozen=True)
class AttackResult:
    """Adversarial scenes and what was done to them; row i is a copy of input scene `scene_index[i]`."""

    batch: SceneBatch  # adversarial batch (unchanged rows where not attacked)
    adv_index: Tensor  # [B'] long, the adversarial agent, -1 where the scene was not attacked
    attacked: Tensor  # [B'] bool
    scene_index: Tensor  # [B'] long; B' = B except for agent="each"
    diagnostics: dict[str, Tensor] = field(default_factory=dict)  # per scene [B']
    skipped: dict[str, int] = field(default_factory=dict)  # scenes left unchanged, by reason
    dense_states: Tensor | None = None  # [B', J, 4] adversarial agent's dense states (AdvDO)
    dense_controls: Tensor | None = None  # [B', J-1, 2] its controls, within the hard bounds
    dense_dt: float | None = None


@contextlib.contextmanager
def attack_mode(predictor: nn.Module, seed: int) -> Iterator[None]:
    """Eval mode, frozen parameters, isolated and seeded RNG, grad enabled; everything restored on exit."""
    require_grad_mode(type(predictor).__name__ + " attack")
    modes = [(m, m.training) for m in predictor.modules()]
    flags = [(p, p.requires_grad) for p in predictor.parameters()]
    try:
        predictor.eval()
        for p, _ in flags:
            p.requires_grad_(False)
        with isolate_rng(), torch.enable_grad():
            torch.manual_seed(seed)
            yield
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)
        for m, mode in modes:
            m.training = mode


def eligible_agents(batch: SceneBatch, min_speed: float = 1.0) -> Tensor:
    """[B, N] bool: scored agents observed at every history step whose mean speed is >= min_speed.

    (They must be scored so that their own prediction errors, the "Motion" metrics, are defined.)
    """
    full = batch.agent_mask & batch.pred_mask & batch.hist_mask.all(-1)
    step = (batch.hist[:, :, 1:] - batch.hist[:, :, :-1]).norm(dim=-1) / batch.dt
    return full & (step.mean(-1) >= min_speed)


def select_adversary(
    batch: SceneBatch, agent: str, min_speed: float = 1.0, seed: int = 0
) -> tuple[Tensor, Tensor, Tensor]:
    """(scene_index [B'], adv_index [B'] (-1: none), skip_reason [B']) for the agent choice rule.

    `closest`: the eligible agent nearest (at the current frame) to another scored agent; `first`: the
    eligible agent with the lowest index; `random`: uniform among eligible ones (seeded); `each`: one row
    per eligible agent (scenes without one appear once, unattacked).
    """
    if agent not in AGENT_CHOICES:
        raise ValueError(f"attack.agent must be one of {AGENT_CHOICES}, got {agent!r}")
    b, n = batch.pred_mask.shape
    ok = eligible_agents(batch, min_speed)
    few = batch.pred_mask.sum(-1) < 2
    ok = ok & ~few[:, None]
    reason = torch.where(few, TOO_FEW_SCORED, torch.where(ok.any(-1), ATTACKED, NO_ELIGIBLE_AGENT))
    scenes = torch.arange(b, device=batch.device)
    if agent == "each":
        pairs = ok.nonzero()  # [M, 2]
        empty = (~ok.any(-1)).nonzero().flatten()
        scene_index = torch.cat([pairs[:, 0], empty])
        adv = torch.cat([pairs[:, 1], torch.full_like(empty, -1)])
        order = torch.argsort(scene_index * (n + 1) + adv + 1)
        return scene_index[order], adv[order], reason[scene_index[order]]
    if agent == "first":
        score = torch.arange(n, device=batch.device, dtype=batch.hist.dtype).expand(b, n)
    elif agent == "random":
        g = torch.Generator().manual_seed(seed)
        score = torch.rand(b, n, generator=g).to(batch.device)
    else:
        cur = batch.current
        dist = (cur[:, :, None] - cur[:, None]).norm(dim=-1)  # [B, N, N]
        other = batch.pred_mask[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=batch.device)
        score = torch.where(other, dist, torch.full_like(dist, float("inf"))).amin(-1)
    score = torch.where(ok, score, torch.full_like(score, float("inf")))
    adv = torch.where(ok.any(-1), score.argmin(-1), torch.full_like(scenes, -1))
    return scenes, adv, reason


def consecutive_windows(batch: SceneBatch, num_frames: int) -> SceneBatch:
    """The L_p window scenes of a long-history batch, window-major: row w B + b is window w of scene b.

    Window w (0 = oldest) sees history steps w .. w + H - 1 (H = hist_len - L_p + 1) and, as its future,
    the next T steps of history ++ future; map, ids and masks are repeated, dense states dropped.
    """
    lp, h, t = num_frames, batch.hist_len - num_frames + 1, batch.fut_len
    b = batch.batch_size
    base = batch.index(torch.arange(b, device=batch.device).repeat(lp)).replace(dense=None)
    track = torch.cat([batch.hist, batch.fut], dim=2)
    track_mask = torch.cat([batch.hist_mask, batch.fut_mask], dim=2)
    return base.replace(
        hist=torch.cat([batch.hist[:, :, w : w + h] for w in range(lp)]),
        heading=torch.cat([batch.heading[:, :, w : w + h] for w in range(lp)]),
        hist_mask=torch.cat([batch.hist_mask[:, :, w : w + h] for w in range(lp)]),
        fut=torch.cat([track[:, :, w + h : w + h + t] for w in range(lp)]),
        fut_mask=torch.cat([track_mask[:, :, w + h : w + h + t] for w in range(lp)]),
    )


class _Scenes:
    """The rows under attack, their adversarial agent and the L_p prediction windows (batched)."""

    def __init__(self, batch: SceneBatch, agent: str, min_speed: float, seed: int, num_frames: int) -> None:
        if num_frames < 1:
            raise ValueError(f"attack.num_frames must be >= 1, got {num_frames}")
        self.hist_len = batch.hist_len - num_frames + 1
        if self.hist_len < 2:
            raise ValueError(
                f"attack.num_frames={num_frames} needs a history of >= {num_frames + 1} steps, "
                f"the batch has {batch.hist_len}"
            )
        scene_index, adv, reason = select_adversary(batch, agent, min_speed, seed)
        self.scene_index, self.reason = scene_index, reason
        self.batch = batch if agent != "each" else batch.index(scene_index)
        self.attacked = adv >= 0
        self.adv_index = adv
        self.adv = adv.clamp(min=0)
        b, n = self.batch.pred_mask.shape
        self.onehot = (torch.arange(n, device=batch.device)[None] == adv[:, None]) & self.attacked[:, None]
        self.num_frames = num_frames
        rows = torch.arange(b, device=batch.device)
        self.adv_hist = self.batch.hist[rows, self.adv]  # [B', H_long, 2]
        self.adv_mask = self.batch.hist_mask[rows, self.adv]
        self.adv_heading = self.batch.heading[rows, self.adv]
        self.adv_track = torch.cat([self.adv_hist, self.batch.fut[rows, self.adv]], dim=1)
        self.adv_track_mask = torch.cat([self.adv_mask, self.batch.fut_mask[rows, self.adv]], dim=1)
        self.base = consecutive_windows(self.batch, num_frames) if num_frames > 1 else self.batch

    def windows(self, hist: Tensor, heading: Tensor) -> tuple[Tensor, Tensor]:
        """Long hist [B', N, H_long, 2] / heading -> window-major [B' L_p, N, H, 2] / [B' L_p, N, H]."""
        if self.num_frames == 1:
            return hist, heading
        h = self.hist_len
        return (
            torch.cat([hist[:, :, w : w + h] for w in range(self.num_frames)]),
            torch.cat([heading[:, :, w : w + h] for w in range(self.num_frames)]),
        )

    def with_adversary(self, adv_hist: Tensor, adv_heading: Tensor) -> SceneBatch:
        """Window batch with the adversarial agent's long history [B', H_long, 2] / heading replaced."""
        sel = self.onehot[:, :, None]
        hist = torch.where(sel[..., None], adv_hist[:, None], self.batch.hist)
        heading = torch.where(sel, adv_heading[:, None], self.batch.heading)
        hist_w, heading_w = self.windows(hist, heading)
        return self.base.replace(hist=hist_w, heading=heading_w)

    def per_scene(self, x: Tensor) -> Tensor:
        """Sum a window-major [B' L_p] quantity over the windows -> [B']."""
        return x.view(self.num_frames, -1).sum(0)

    def targets(self, target: str) -> Tensor:
        return target_mask(self.base.pred_mask, self.adv.repeat(self.num_frames), target)

    def others_valid(self, batch: SceneBatch) -> Tensor:
        """[B' L_p, N, H] steps of agents other than the adversarial one (for l_col)."""
        onehot = self.onehot.repeat(self.num_frames, 1)
        return batch.hist_mask & (batch.agent_mask & ~onehot)[..., None]

    def adv_window_hist(self, batch: SceneBatch) -> Tensor:
        rows = torch.arange(batch.batch_size, device=batch.device)
        return batch.hist[rows, self.adv.repeat(self.num_frames)]

    def output(self, adv_hist: Tensor, adv_heading: Tensor, replace: Tensor) -> SceneBatch:
        """Long batch with the adversarial agent replaced in the rows where `replace` [B'] holds."""
        sel = (self.onehot & replace[:, None])[:, :, None]
        hist = torch.where(sel[..., None], adv_hist[:, None], self.batch.hist)
        heading = torch.where(sel, adv_heading[:, None], self.batch.heading)
        return self.batch.replace(hist=hist, heading=heading)

    def skipped(self) -> dict[str, int]:
        return {name: int((self.reason == code).sum()) for code, name in SKIP_NAMES.items()}

    def deviation(self, adv_hist: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, max) distance [B'] of a history from the original at the observed steps."""
        d = (adv_hist - self.adv_hist).norm(dim=-1)
        m = self.adv_mask.to(d.dtype)
        return (d * m).sum(-1) / m.sum(-1).clamp(min=1), torch.where(
            self.adv_mask, d, torch.zeros_like(d)
        ).amax(-1)


def varying_agents(predictor: nn.Module, scenes: _Scenes) -> contextlib.AbstractContextManager:
    """Tell the predictor that only the adversarial agents change (`Predictor.varying_agents`)."""
    hook = getattr(predictor, "varying_agents", None)
    if hook is None:
        return contextlib.nullcontext()
    return hook(scenes.base, scenes.onehot.repeat(scenes.num_frames, 1))


def _objectives(
    scored: list[Tensor],
    benign: Tensor | None = None,
    best: Tensor | None = None,
    loss: Tensor | None = None,
) -> dict[str, Tensor]:
    """Objective diagnostics: of the input and the kept candidate (iterate=best: pass benign, best and
    loss), else of the first and the last scored iterate (iterate=last; none when nothing was scored)."""
    if best is not None:
        return {"objective_benign": benign.detach(), "objective": best.detach(), "loss": loss.detach()}
    if not scored:
        return {}
    return {"objective_first": scored[0], "objective_last_scored": scored[-1]}


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"attack.{name} must be one of {choices}, got {value!r}")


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
        target: str = "all",
        kind: str = "ade",
        agent: str = "closest",
        min_speed: float = 1.0,
        num_frames: int = 1,
        num_samples: int | None = None,
        factor: int = 5,
        recon_steps: int = 5,
        recon_lr: float = 0.02,
        bounds: PhysicalBounds | Mapping | None = None,
        iterate: str = "best",
        seed: int = 0,
    ) -> None:
        _check_choice("mode", mode, MODES)
        _check_choice("iterate", iterate, ITERATES)
        _check_choice("target", target, TARGETS)
        _check_choice("kind", kind, KINDS)
        _check_choice("agent", agent, AGENT_CHOICES)
        if steps < 0:
            raise ValueError(f"attack.steps must be >= 0, got {steps}")
        if mode == "opt_end" and num_frames > 1:
            raise ValueError(
                "attack.mode=opt_end does not apply to consecutive frames (attack.num_frames > 1)"
            )
        self.mode, self.steps = mode, steps
        self.step_size = (acc_step, curvature_step)
        self.alpha, self.beta, self.gamma, self.eps = alpha, beta, gamma, eps
        self.target, self.kind, self.agent, self.min_speed = target, kind, agent, min_speed
        self.num_frames, self.num_samples = num_frames, num_samples
        self.factor, self.recon_steps, self.recon_lr = factor, recon_steps, recon_lr
        self.bounds = (
            PhysicalBounds(**bounds) if isinstance(bounds, Mapping) else (bounds or PhysicalBounds())
        )
        self.iterate, self.seed = iterate, seed

    def integrate(self, anchor: Tensor, controls: Tensor, dt: float) -> Tensor:
        """Dense states from the fixed anchor state: forward (opt_init) or backward (opt_end)."""
        if self.mode == "opt_init":
            return rollout(anchor, controls, dt)
        return rollout_backward(anchor, controls, dt)

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        with attack_mode(predictor, self.seed):
            scenes = _Scenes(batch, self.agent, self.min_speed, self.seed, self.num_frames)
            with varying_agents(predictor, scenes):
                return self._run(predictor, scenes)

    def _loss(
        self,
        predictor: nn.Module,
        scenes: _Scenes,
        window_batch: SceneBatch,
        states: Tensor,
        controls: Tensor,
        dense_orig: Tensor,
        dt: float,
        targets: Tensor,
        k: int,
    ) -> tuple[Tensor, Tensor]:
        """(attack loss to minimise [B'], l_obj [B']) for dense adversarial states [B', J, 4]."""
        pred = predictor(window_batch, num_samples=k)
        obj = scenes.per_scene(
            l_obj(pred.samples, window_batch.fut, window_batch.fut_mask, targets, self.kind)
        )
        col = scenes.per_scene(
            l_col(scenes.adv_window_hist(window_batch), window_batch.hist, scenes.others_valid(window_batch))
        )
        f, h = self.factor, scenes.hist_len
        span = (h - 1) * f + 1
        bh = sum(
            l_bh(states[:, w * f : w * f + span, :2], dense_orig[:, w * f : w * f + span], self.eps)
            for w in range(scenes.num_frames)
        )
        loss = (
            -obj + self.alpha * col + self.beta * bh + self.gamma * l_dyn(states, controls, dt, self.bounds)
        )
        return torch.where(scenes.attacked, loss, torch.zeros_like(loss)), obj

    def _run(self, predictor: nn.Module, scenes: _Scenes) -> AttackResult:
        batch = scenes.batch
        k = self.num_samples or getattr(predictor, "default_num_samples", 5)
        f = self.factor
        recon = reconstruct(
            scenes.adv_hist,
            scenes.adv_mask,
            batch.dt,
            f,
            self.recon_steps,
            self.recon_lr,
            bounds=self.bounds,
            heading=scenes.adv_heading,
        )
        dt = recon.dense_dt
        dense_orig = recon.states[..., :2]
        anchor = recon.states[:, 0] if self.mode == "opt_init" else recon.states[:, -1]
        targets = scenes.targets(self.target)
        keep_best = self.iterate == "best"
        if keep_best:  # candidate 0: the unmodified input, scored with the reconstruction as its dense path
            with torch.no_grad():
                best_loss, best_obj = self._loss(
                    predictor, scenes, scenes.base, recon.states, recon.controls, dense_orig, dt, targets, k
                )
            benign_obj = best_obj
        controls = self.bounds.project(recon.controls)
        states = self.integrate(anchor, controls, dt)
        best_u, best_states = controls, states
        best_step = torch.zeros_like(scenes.adv_index)
        step = controls.new_tensor(self.step_size)
        active = scenes.attacked[:, None, None]
        scored: list[Tensor] = []  # l_obj of each scored iterate (iterate="last")
        for i in range(self.steps + 1 if self.steps > 0 else 0):
            final = i == self.steps
            if final and not keep_best:
                break
            u = controls.detach().requires_grad_(not final)
            with torch.enable_grad() if not final else torch.no_grad():
                states = self.integrate(anchor, u, dt)
                window_batch = scenes.with_adversary(states[:, ::f, :2], wrap_angle(states[:, ::f, 2]))
                loss, obj = self._loss(predictor, scenes, window_batch, states, u, dense_orig, dt, targets, k)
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
                controls = self.bounds.project(controls - update)
        if not keep_best and self.steps > 0:  # the final iterate, unscored
            best_u = controls
            with torch.no_grad():
                best_states = self.integrate(anchor, controls, dt)
            # candidate numbering as for `best`: 0 the input, 1 + i the iterate after i sign steps
            best_step = torch.where(scenes.attacked, torch.full_like(best_step, self.steps + 1), best_step)
        best_states, best_u = best_states.detach(), best_u.detach()
        changed = best_step > 0
        adv_hist = torch.where(changed[:, None, None], best_states[:, ::f, :2], scenes.adv_hist)
        adv_heading = torch.where(changed[:, None], wrap_angle(best_states[:, ::f, 2]), scenes.adv_heading)
        mean_dev, max_dev = scenes.deviation(adv_hist)
        return AttackResult(
            batch=scenes.output(adv_hist, adv_heading, changed),
            adv_index=torch.where(scenes.attacked, scenes.adv_index, torch.full_like(scenes.adv_index, -1)),
            attacked=scenes.attacked,
            scene_index=scenes.scene_index,
            diagnostics={
                "skip_reason": scenes.reason,
                **(
                    _objectives(scored, benign_obj, best_obj, best_loss) if keep_best else _objectives(scored)
                ),
                "best_step": best_step,
                "fit_error": recon.fit_error,
                "deviation_mean": mean_dev,
                "deviation_max": max_dev,
            },
            skipped=scenes.skipped(),
            dense_states=best_states,
            dense_controls=best_u,
            dense_dt=dt,
        )


def _heading_follow(orig: Tensor, new: Tensor, heading: Tensor, min_step: float = 0.05) -> Tensor:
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
    physical control bounds (acceleration and curvature, not heading change) for `physical`. Only the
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
    ) -> None:
        _check_choice("bounds", bounds, ("stats", "physical"))
        _check_choice("iterate", iterate, ITERATES)
        _check_choice("target", target, TARGETS)
        _check_choice("kind", kind, KINDS)
        _check_choice("agent", agent, AGENT_CHOICES)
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
        self.physical = (
            PhysicalBounds(**physical) if isinstance(physical, Mapping) else (physical or PhysicalBounds())
        )
        self.steps, self.step_size, self.max_offset, self.shrink = steps, step_size, max_offset, shrink
        self.target, self.kind, self.agent, self.min_speed = target, kind, agent, min_speed
        self.num_samples, self.iterate, self.seed = num_samples, iterate, seed
        self.fixed_current = fixed_current

    def follow(self, orig: Tensor, hist: Tensor, heading: Tensor) -> Tensor:
        """The perturbed history's heading; with `fixed_current` the current one stays annotated."""
        out = _heading_follow(orig, hist, heading)
        if self.fixed_current:
            out = torch.cat([out[:, :-1], heading[:, -1:]], dim=1)
        return out

    def violated(self, track: Tensor, mask: Tensor, dt: float) -> Tensor:
        if self.bounds == "stats":
            return self.stats.violated(track, mask, dt)
        return physical_violated(track, mask, dt, self.physical)

    def checked_track(self, scenes: _Scenes) -> tuple[Tensor, Tensor]:
        """The adversarial agent's track up to the last step of a bound term that involves a history point
        (jerk spans 4 points, the physical controls 3)."""
        end = scenes.adv_hist.shape[1] + (3 if self.bounds == "stats" else 2)
        return scenes.adv_track[:, :end], scenes.adv_track_mask[:, :end]

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        with attack_mode(predictor, self.seed):
            scenes = _Scenes(batch, self.agent, self.min_speed, self.seed, 1)
            with varying_agents(predictor, scenes):
                return self._run(predictor, scenes)

    def _constrain(self, scenes: _Scenes, delta: Tensor, dt: float) -> Tensor:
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

    def _run(self, predictor: nn.Module, scenes: _Scenes) -> AttackResult:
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
                "skip_reason": scenes.reason,
                **(_objectives(scored, scored[0], best_obj, best_loss) if keep_best else _objectives(scored)),
                "best_step": best_step,
                "original_infeasible": infeasible,
                "deviation_mean": mean_dev,
                "deviation_max": max_dev,
            },
            skipped=scenes.skipped(),
        )


class NoAttack:
    """The benign row: chooses the adversarial agent like the attacks (for Motion / Interaction splits)."""

    def __init__(self, agent: str = "closest", min_speed: float = 1.0, seed: int = 0) -> None:
        _check_choice("agent", agent, AGENT_CHOICES)
        self.agent, self.min_speed, self.seed = agent, min_speed, seed

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        scenes = _Scenes(batch, self.agent, self.min_speed, self.seed, 1)
        zero = torch.zeros_like(scenes.adv_mask, dtype=batch.hist.dtype).sum(-1)
        return AttackResult(
            batch=scenes.batch,
            adv_index=torch.where(scenes.attacked, scenes.adv_index, torch.full_like(scenes.adv_index, -1)),
            attacked=scenes.attacked,
            scene_index=scenes.scene_index,
            diagnostics={"skip_reason": scenes.reason, "deviation_mean": zero, "deviation_max": zero},
            skipped=scenes.skipped(),
        )
