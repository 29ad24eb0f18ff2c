"""Adaptive evaluation: per scene, the worst of several strong attacks, judged on latent draws that none
of them optimised on (`attack=adaptive`, conf/attack/adaptive.yaml).

A robustness claim must hold against an attacker who adapts (Carlini et al., "On evaluating adversarial
robustness", 2019; Athalye et al., 2018). `Adaptive` runs every candidate attack (by default AdvDO Opt-init
and Opt-end with 100 steps, each from the original and from random starts inside the bounds and the
tube, and Opt-init with expectation over transformation over the predictor's latent draws), scores each
candidate's adversarial batch with *selection draws* (latent samples under a seed that no candidate
attacked with, and that the evaluation, which scores with its own seed, does not use either), and keeps
for every scene the candidate with the largest mean best-of-K ADE over the scene's scored agents. A model
that only masks gradients looks robust to PGD but not to the random starts, which need no gradient.

Every candidate must select the same scenes (not `agent="each"`); rows keep the chosen candidate's
adversarial agent, history, heading, dense path and diagnostics (the keys all candidates share), and
`diagnostics["candidate"]` says which one (index into `names`).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from advdo.losses import l_obj
from advdo.scenes import AttackResult, attack_mode
from advdo.seeding import derive_seed
from data.batch import SceneBatch

SELECTION, RESTART = 7, 8  # purposes of derived seeds (distinct from trainers.regimes')


class Adaptive:
    """Worst case per scene over `candidates` (module docstring).

    candidates: {name: {"attack": attack, "restarts": R}}: restart 0 is the attack as configured but from
    the original input, restarts 1 .. R - 1 copies with `random_start` (required then); every run gets
    its own derived seed. selection_draws: latent draws averaged to score each candidate. steps: if given,
    the PGD steps of every gradient candidate (those configured with steps > 0; the random search keeps
    0), e.g. 30 for the paper's budget, where 100 steps gained nothing (docs/eval.md).
    """

    def __init__(
        self,
        candidates: Mapping[str, Mapping],
        selection_draws: int = 2,
        num_samples: int | None = None,
        seed: int = 0,
        steps: int | None = None,
    ) -> None:
        if not candidates:
            raise ValueError("attack.candidates must name at least one attack")
        if selection_draws < 1:
            raise ValueError(f"attack.selection_draws must be >= 1, got {selection_draws}")
        if steps is not None and steps < 1:
            raise ValueError(f"attack.steps must be >= 1 (or null: each candidate's own), got {steps}")
        self.runs: list[tuple[str, object]] = []
        for name, spec in candidates.items():
            attack, restarts = spec["attack"], int(spec.get("restarts", 1))
            if restarts < 1:
                raise ValueError(f"attack.candidates.{name}.restarts must be >= 1, got {restarts}")
            if getattr(attack, "agent", None) == "each":
                raise ValueError(f"attack.candidates.{name}: agent='each' changes the rows; not supported")
            if restarts > 1 and getattr(attack, "random_start", None) is None:
                raise ValueError(
                    f"attack.candidates.{name}.restarts={restarts} needs attack.random_start (restarts "
                    "from the same start would repeat the same run)"
                )
            for r in range(restarts):
                run = copy.copy(attack)
                if r == 0 and hasattr(run, "random_start"):
                    run.random_start = None  # restart 0 starts from the original
                if steps is not None and getattr(run, "steps", 0) > 0:
                    run.steps = steps
                if hasattr(run, "seed"):  # 63-bit derived seeds: never the evaluation's seed + batch index
                    run.seed = derive_seed(seed, RESTART, len(self.runs), r)
                self.runs.append((f"{name}/{r}", run))
        self.selection_draws, self.num_samples, self.seed = selection_draws, num_samples, seed

    @property
    def names(self) -> list[str]:
        return [name for name, _ in self.runs]

    def score(self, predictor: nn.Module, batch: SceneBatch, k: int) -> Tensor:
        """Mean best-of-K ADE over the scored agents of each scene [B], on the selection draws."""
        with attack_mode(predictor, derive_seed(self.seed, SELECTION)), torch.no_grad():
            return (
                sum(
                    l_obj(predictor(batch, num_samples=k).samples, batch.fut, batch.fut_mask, batch.pred_mask)
                    for _ in range(self.selection_draws)
                )
                / self.selection_draws
            )

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        k = self.num_samples or getattr(predictor, "default_num_samples", 5)
        results = [run(predictor, batch) for _, run in self.runs]
        first = results[0]
        for (name, _), result in zip(self.runs, results, strict=True):
            if not torch.equal(result.scene_index, first.scene_index):
                raise ValueError(f"adaptive candidate {name} selected other scenes than {self.runs[0][0]}")
        scores = torch.stack([self.score(predictor, r.batch, k) for r in results])  # [C, B']
        unattacked = torch.stack([~r.attacked for r in results])
        scores = scores.masked_fill(unattacked, -torch.inf)  # a candidate that skipped a scene cannot win it
        pick = scores.argmax(0)  # [B']
        return merge(results, pick)


def merge(results: list[AttackResult], pick: Tensor) -> AttackResult:
    """Row i of the result is row i of results[pick[i]]."""

    def choose(values: list[Tensor]) -> Tensor:
        stacked = torch.stack(values)  # [C, B', ...]
        index = pick.view(1, -1, *([1] * (stacked.dim() - 2))).expand(1, *stacked.shape[1:])
        return stacked.gather(0, index)[0]

    first = results[0]
    keys = set.intersection(*(set(r.diagnostics) for r in results))
    diagnostics = {
        key: choose([r.diagnostics[key] for r in results])
        for key in sorted(keys)
        if all(r.diagnostics[key].shape == first.diagnostics[key].shape for r in results)
    }
    diagnostics["candidate"] = pick
    dense = [r.dense_states for r in results]
    same_dense = all(d is not None and d.shape == dense[0].shape for d in dense)
    controls = [r.dense_controls for r in results]
    return AttackResult(
        batch=first.batch.replace(
            hist=choose([r.batch.hist for r in results]), heading=choose([r.batch.heading for r in results])
        ),
        adv_index=choose([r.adv_index for r in results]),
        attacked=choose([r.attacked for r in results]),
        scene_index=first.scene_index,
        diagnostics=diagnostics,
        skipped=first.skipped,
        dense_states=choose(dense) if same_dense else None,
        dense_controls=choose(controls) if same_dense else None,
        dense_dt=first.dense_dt,
    )
