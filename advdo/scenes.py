"""What every attack shares: the result type, attack hygiene, and which scenes and agents are attacked.

- `AttackResult` (contract): the adversarial batch, which agent was adversarial, per-scene diagnostics.
- `attack_mode`: eval mode, frozen parameters, isolated and seeded RNG, grad enabled; all restored.
- Scene and adversary selection. Scenes with fewer than 2 scored agents are not attacked. Candidates are
  the scored agents observed at every history step with mean speed >= `min_speed` (the AdvDO authors'
  frame filter) whose history the bounded stage-1 fit explains (`advdo.reconstruct`: a trajectory inside
  the hard bounds within `FIT_TOL` of every observed point). A candidate without such a fit is never the
  adversary: AdvDO could not start from it without moving the history before its first step, and every
  attack (search included) picks from the same candidates, so every row of a robustness table scores the
  same agents. Such agents are counted per scene (`candidates`, `unfit_candidates`); a scene whose
  candidates all lack a fit is skipped as `no_feasible_agent`.
- `AttackScenes`: the rows under attack, their adversary, its stage-1 fit and the L_p prediction windows.
- `NoAttack`: the benign row of a robustness table; picks the same adversary, changes nothing.

Consecutive frames (`num_frames` = L_p): the input batch's history holds H + L_p - 1 steps (the L_p
windows' histories overlap) and its future the T steps after the last frame. Window w (0 = oldest) sees
history steps w .. w + H - 1 and, as its future, the next T steps of history ++ future (masks as usual;
`pred_mask` = the agents scored in every window).
"""

from __future__ import annotations

import contextlib
import copy
import weakref
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

import torch
from lightning.pytorch.utilities.seed import isolate_rng
from torch import Tensor, nn

from advdo.bounds import PhysicalBounds
from advdo.fit_cache import FitCache
from advdo.losses import target_mask
from advdo.reconstruct import FIT_TOL, reconstruct, require_grad_mode
from data.batch import SceneBatch

AGENT_CHOICES = ("closest", "first", "random", "each")
ITERATES = ("best", "last")

# reasons a scene is not attacked (codes in AttackResult.diagnostics["skip_reason"])
ATTACKED, TOO_FEW_SCORED, NO_ELIGIBLE_AGENT, NO_FEASIBLE_AGENT = 0, 1, 2, 3
SKIP_NAMES = {
    TOO_FEW_SCORED: "too_few_scored",
    NO_ELIGIBLE_AGENT: "no_eligible_agent",
    NO_FEASIBLE_AGENT: "no_feasible_agent",
}


def physical_bounds(bounds: PhysicalBounds | Mapping | None) -> PhysicalBounds:
    """A config's `bounds` mapping (overrides of PhysicalBounds' defaults) as PhysicalBounds."""
    if isinstance(bounds, PhysicalBounds):
        return bounds
    return PhysicalBounds(**(bounds or {}))


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"attack.{name} must be one of {choices}, got {value!r}")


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
    batch: SceneBatch, agent: str, min_speed: float = 1.0, seed: int = 0, feasible: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """(scene_index [B'], adv_index [B'] (-1: none), skip_reason [B']) for the agent choice rule.

    Candidates: `eligible_agents` that are also `feasible` [B, N] (default: all eligible ones).
    `closest`: the candidate nearest (at the current frame) to another scored agent; `first`: the
    candidate with the lowest index; `random`: uniform among candidates (seeded); `each`: one row
    per candidate (scenes without one appear once, unattacked).
    """
    check_choice("agent", agent, AGENT_CHOICES)
    b, n = batch.pred_mask.shape
    few = batch.pred_mask.sum(-1) < 2
    eligible = eligible_agents(batch, min_speed) & ~few[:, None]
    ok = eligible if feasible is None else eligible & feasible
    reason = torch.where(
        few,
        TOO_FEW_SCORED,
        torch.where(
            ok.any(-1), ATTACKED, torch.where(eligible.any(-1), NO_FEASIBLE_AGENT, NO_ELIGIBLE_AGENT)
        ),
    )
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


_last_fit: tuple | None = None  # (weak reference to the batch, its key, the fits): see candidate_fits


def candidate_fits(
    batch: SceneBatch, min_speed: float, bounds: PhysicalBounds, factor: int, cache: FitCache | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """(eligible [B, N], fit_index [B, N] (-1: not a candidate), dense states [M, J, 4], controls
    [M, J-1, 2], fit errors [M]) of the candidate adversaries: the stage-1 fit of every eligible agent.

    The last batch's fits are kept: the attacks of one robustness evaluation run on the same batch
    object one after the other, so all but the first reuse them (the bounded fit is deterministic).
    With a `cache` (adversarial training), fits of records seen in an earlier epoch are served from it
    and only the others are fitted (`advdo.fit_cache`).
    """
    global _last_fit
    key = (min_speed, bounds, factor, batch.hist.data_ptr())
    if _last_fit is not None and _last_fit[0]() is batch and _last_fit[1] == key:
        return _last_fit[2]
    eligible = eligible_agents(batch, min_speed) & (batch.pred_mask.sum(-1) >= 2)[:, None]
    cand = eligible.nonzero(as_tuple=True)  # fitted once for selection and attack
    fit_index = torch.full_like(batch.agent_type, -1)
    fit_index[cand] = torch.arange(len(cand[0]), device=batch.device)
    j = (batch.hist_len - 1) * factor + 1
    keyed = batch.agent_id is not None and batch.frame is not None and bool(batch.scene_name)
    if len(cand[0]) and cache is not None and keyed:  # a hand-made batch without record ids: no cache
        states, controls, fit = cached_fits(batch, cand, bounds, factor, cache)
    elif len(cand[0]):
        states, controls, fit = fit_agents(batch, cand, bounds, factor)
    else:
        states = batch.hist.new_zeros(0, j, 4)
        controls, fit = batch.hist.new_zeros(0, j - 1, 2), batch.hist.new_zeros(0)
    out = (eligible, fit_index, states, controls, fit)
    _last_fit = (weakref.ref(batch), key, out)
    return out


def fit_agents(
    batch: SceneBatch, agents: tuple[Tensor, Tensor], bounds: PhysicalBounds, factor: int
) -> tuple[Tensor, Tensor, Tensor]:
    """(dense states, controls, fit errors) of the stage-1 fits of `agents` (scene, agent indices)."""
    recon = reconstruct(
        batch.hist[agents],
        batch.hist_mask[agents],
        batch.dt,
        factor,
        bounds=bounds,
        heading=batch.heading[agents],
    )
    return recon.states, recon.controls, recon.fit_error


def cached_fits(
    batch: SceneBatch, cand: tuple[Tensor, Tensor], bounds: PhysicalBounds, factor: int, cache: FitCache
) -> tuple[Tensor, Tensor, Tensor]:
    """`fit_agents` of the candidates, served from `cache` where it holds their history's fit."""
    keys = cache.query_keys(batch.scene_name, batch.frame, batch.agent_id[cand], cand[0])
    hist, heading = batch.hist[cand].detach(), batch.heading[cand][:, -1].detach()
    hit, states, controls, fit = cache.lookup(keys, hist, heading)
    miss = (~hit).nonzero().flatten()
    if not len(miss):
        return states, controls, fit
    new = fit_agents(batch, (cand[0][miss], cand[1][miss]), bounds, factor)
    cache.insert(keys[miss.cpu()], hist[miss], heading[miss], *new)
    if states is None:
        return new
    states, controls, fit = states.clone(), controls.clone(), fit.clone()
    states[miss], controls[miss], fit[miss] = new
    return states, controls, fit


class AttackScenes:
    """The rows under attack, their adversarial agent, its stage-1 fit and the L_p prediction windows."""

    def __init__(
        self,
        batch: SceneBatch,
        agent: str,
        min_speed: float,
        seed: int,
        num_frames: int,
        bounds: PhysicalBounds,
        factor: int = 5,
        fit_cache: FitCache | None = None,
    ) -> None:
        if num_frames < 1:
            raise ValueError(f"attack.num_frames must be >= 1, got {num_frames}")
        self.hist_len = batch.hist_len - num_frames + 1
        if self.hist_len < 2:
            raise ValueError(
                f"attack.num_frames={num_frames} needs a history of >= {num_frames + 1} steps, "
                f"the batch has {batch.hist_len}"
            )
        eligible, fit_index, states, controls, fit = candidate_fits(
            batch, min_speed, bounds, factor, fit_cache
        )
        feasible = torch.zeros_like(eligible)
        feasible[eligible.nonzero(as_tuple=True)] = fit <= FIT_TOL
        have_fits, j = len(fit) > 0, states.shape[1]
        scene_index, adv, reason = select_adversary(batch, agent, min_speed, seed, feasible)
        self.scene_index, self.reason = scene_index, reason
        self.batch = batch if agent != "each" else batch.index(scene_index)
        self.attacked = adv >= 0
        self.adv_index = adv
        self.adv = adv.clamp(min=0)
        b, n = self.batch.pred_mask.shape
        self.onehot = (torch.arange(n, device=batch.device)[None] == adv[:, None]) & self.attacked[:, None]
        self.candidates = eligible.sum(-1)[scene_index]
        self.unfit_candidates = (eligible & ~feasible).sum(-1)[scene_index]
        # the adversary's stage-1 fit (zeros for rows that are not attacked)
        row_fit = fit_index[scene_index, self.adv].clamp(min=0)
        keep = self.attacked[:, None, None]
        self.dense_dt = batch.dt / factor
        self.recon_states = (
            torch.where(keep, states[row_fit], 0.0) if have_fits else states.new_zeros(b, j, 4)
        )
        self.recon_controls = (
            torch.where(keep, controls[row_fit], 0.0) if have_fits else controls.new_zeros(b, j - 1, 2)
        )
        self.fit_error = torch.where(self.attacked, fit[row_fit], 0.0) if have_fits else fit.new_zeros(b)
        self.num_frames = num_frames
        rows = torch.arange(b, device=batch.device)
        self.adv_hist = self.batch.hist[rows, self.adv]  # [B', H_long, 2]
        self.adv_mask = self.batch.hist_mask[rows, self.adv]
        self.adv_heading = self.batch.heading[rows, self.adv]
        self.adv_track = torch.cat([self.adv_hist, self.batch.fut[rows, self.adv]], dim=1)
        self.adv_track_mask = torch.cat([self.adv_mask, self.batch.fut_mask[rows, self.adv]], dim=1)
        self.base = consecutive_windows(self.batch, num_frames) if num_frames > 1 else self.batch

    ROW_FIELDS = (
        "scene_index",
        "reason",
        "attacked",
        "adv_index",
        "adv",
        "onehot",
        "candidates",
        "unfit_candidates",
        "recon_states",
        "recon_controls",
        "fit_error",
        "adv_hist",
        "adv_mask",
        "adv_heading",
        "adv_track",
        "adv_track_mask",
    )

    def subset(self, rows: Tensor) -> AttackScenes:
        """The same selection restricted to `rows` [R] (e.g. the attacked ones), without refitting."""
        sub = copy.copy(self)
        for name in self.ROW_FIELDS:
            setattr(sub, name, getattr(self, name)[rows])
        sub.batch = self.batch.index(rows)
        sub.base = consecutive_windows(sub.batch, self.num_frames) if self.num_frames > 1 else sub.batch
        return sub

    def expand(self, rows: Tensor, sub: AttackResult) -> AttackResult:
        """The result of an attack run on `subset(rows)`, put back into every row (the others unchanged,
        their per-row diagnostics 0)."""
        b = len(self.attacked)

        def scatter(value: Tensor | None, base: Tensor | None = None) -> Tensor | None:
            if value is None:
                return None
            full = value.new_zeros((b, *value.shape[1:])) if base is None else base.clone()
            full[rows] = value
            return full

        diagnostics = {key: scatter(value) for key, value in sub.diagnostics.items()}
        diagnostics.update(self.selection_diagnostics())
        return AttackResult(
            batch=self.batch.replace(
                hist=scatter(sub.batch.hist, self.batch.hist),
                heading=scatter(sub.batch.heading, self.batch.heading),
            ),
            adv_index=torch.where(self.attacked, self.adv_index, torch.full_like(self.adv_index, -1)),
            attacked=self.attacked,
            scene_index=self.scene_index,
            diagnostics=diagnostics,
            skipped=self.skipped(),
            dense_states=scatter(sub.dense_states),
            dense_controls=scatter(sub.dense_controls),
            dense_dt=sub.dense_dt,
        )

    def selection_diagnostics(self) -> dict[str, Tensor]:
        """Per-row skip reason and candidate counts, for every attack's diagnostics."""
        return {
            "skip_reason": self.reason,
            "candidates": self.candidates,
            "unfit_candidates": self.unfit_candidates,
        }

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


def varying_agents(predictor: nn.Module, scenes: AttackScenes) -> contextlib.AbstractContextManager:
    """Tell the predictor that only the adversarial agents change (`Predictor.varying_agents`)."""
    hook = getattr(predictor, "varying_agents", None)
    if hook is None:
        return contextlib.nullcontext()
    return hook(scenes.base, scenes.onehot.repeat(scenes.num_frames, 1))


def run_on_attacked(
    predictor: nn.Module, scenes: AttackScenes, run: Callable[[nn.Module, AttackScenes], AttackResult]
) -> AttackResult:
    """`run(predictor, scenes)` on the attacked rows only: the predictor never sees the scenes that are
    not attacked (on nuScenes val about half of every batch), and they come back unchanged."""
    rows = scenes.attacked.nonzero().flatten()
    if len(rows) in (0, len(scenes.attacked)):
        with varying_agents(predictor, scenes):
            return run(predictor, scenes)
    sub = scenes.subset(rows)
    with varying_agents(predictor, sub):
        return scenes.expand(rows, run(predictor, sub))


def objectives(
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


class NoAttack:
    """The benign row: chooses the adversarial agent like the attacks (for Motion / Interaction splits)."""

    def __init__(
        self,
        agent: str = "closest",
        min_speed: float = 1.0,
        bounds: PhysicalBounds | Mapping | None = None,
        factor: int = 5,
        seed: int = 0,
    ) -> None:
        check_choice("agent", agent, AGENT_CHOICES)
        self.agent, self.min_speed, self.seed = agent, min_speed, seed
        self.bounds, self.factor = physical_bounds(bounds), factor

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        scenes = AttackScenes(batch, self.agent, self.min_speed, self.seed, 1, self.bounds, self.factor)
        zero = torch.zeros_like(scenes.adv_mask, dtype=batch.hist.dtype).sum(-1)
        return AttackResult(
            batch=scenes.batch,
            adv_index=torch.where(scenes.attacked, scenes.adv_index, torch.full_like(scenes.adv_index, -1)),
            attacked=scenes.attacked,
            scene_index=scenes.scene_index,
            diagnostics={
                **scenes.selection_diagnostics(),
                "fit_error": scenes.fit_error,
                "deviation_mean": zero,
                "deviation_max": zero,
            },
            skipped=scenes.skipped(),
        )
