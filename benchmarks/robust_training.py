"""Cost of robust training: epochs per regime (median of repeated passes), same data and model, one run; JSON.

python -m benchmarks.robust_training [--model lstm|agentformer_small] [--steps 10] [--num-train 256]
                                    [--repeats 5]
python -m benchmarks.robust_training --data nuscenes --model agentformer_small|trajectron --batch 32

`--data nuscenes` times the first --num-train records of train:fit (the robust fine-tuning split; needs
ADVDO_DATA_ROOT); Trajectron++ gets its nuScenes recipe's vehicle node type.

Each regime (benign, adversarial with K = --steps PGD steps of AdvDO Opt-init, augment) builds its module
from the same Hydra config as `train.py` (same seed, so the same initial weights) and times epochs of
`training_step` + backward + Adam step over the same generator batches (a warm-up batch first; the
median of --repeats passes). Target:
adversarial <= (2K + 3) / 3 benign epochs (an attack step is one forward plus an input-only backward, ~2
forward costs; a training step one forward plus a full backward, ~3).

Breakdown (first batch, mean of 3), of the training attack as the adversarial regime runs it (its
`attack_iterate`, default `last`, reported as `attack_iterate`): `train_step_ms`; `attack_fixed_ms` (the
attack with 0 steps: agent selection and the stage-1 fit; with `best` also scoring the input);
`attack_step_ms` (each PGD step); and
`predictor_fwd_input_bwd_ms`, the predictor's own forward + input-only backward in eval mode with frozen
parameters (the floor of an attack step). The target assumes that floor is 2/3 of a training step;
`floor_adversarial_over_benign` = 1 + K * floor / training step is the ratio an attack with no work of its
own (no reconstruction, dynamics or losses) would reach, so `floor_meets_target` false means the model
alone rules the target out (its K-sample forward + input backward costs more than 2/3 of a training step).

The regime options beyond the paper are timed as variants of the adversarial regime (`VARIANTS`: hybrid
schedule, consistency, adversarial + augmentation, deterministic attack path, `fgsm_rs` (the fast
training attack of `experiment=rob_ours_fast`: a random start and one sign step of 10x the step size),
`tuned` (`rob_ours_tuned`: PGD-10 and the clean loss on every batch), `sparse` / `sparse_fast`
(`rob_ours_sparse[_fast]`: the tuned hybrid in expectation, PGD-10 / the fast attack on a stratified 21 %
of the batches, the clean loss on the rest; `<variant>_attacked_batches` says how many of the epoch's
batches were attacked)): `<variant>_epoch_s` and `<variant>_over_benign`. `fast_over_benign` is the
epoch of the fast recipe under the parity pilot (`fast_recipe`, `FAST_RECIPE`) over the benign one,
beside `adversarial_over_benign` (PGD with --steps steps, every batch). Every pass after the first serves
the stage-1 fits from the regime's fit cache (`advdo.fit_cache`), as every training epoch after the
first does; `adversarial_first_pass_over_benign` is the first pass (all fits made), the cost of a
one-epoch fine-tuning.

Augmentation, on the fly vs precomputed per epoch: `augment_on_the_fly_s` is the augmenter alone over
the epoch's batches (as the regime runs it), `augment_precompute_s` the augmenter over the same scenes
in chunks of --precompute-chunk scenes (what a per-epoch precompute would cost, before storing it).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import lightning as L
import torch
from hydra import compose, initialize_config_dir
from torch.utils.data import DataLoader

from advdo.scenes import attack_mode
from benchmarks.report import cpu_model, emit_json
from data.datamodule import datamodule_from_config
from train import build_module
from trainers.regimes import AUGMENT, build_regime, derive_seed, with_steps

CONF = Path(__file__).resolve().parents[1] / "conf"


def config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="train", overrides=overrides)


# the regime options beyond the paper, timed as variants of regime=adversarial
VARIANTS = {
    "hybrid": ["regime.clean_weight=0.5", "regime.clean_weight_start=1.0", "regime.schedule_epochs=4"],
    "consistency": ["regime.consistency_weight=1.0"],
    "adversarial_augment": ["experiment=rob_ours_aug"],
    "deterministic": ["regime.deterministic_attack=true"],
    "fgsm_rs": ["experiment=rob_ours_fast", "regime.attack_steps=1"],
    "tuned": ["experiment=rob_ours_tuned"],
    "sparse": ["experiment=rob_ours_sparse"],
    # a value override beats an experiment's value whatever the order: the fast rows restate their one step
    "sparse_fast": ["experiment=rob_ours_sparse_fast", "regime.attack_steps=1"],
}
# the variant reported as `fast_over_benign`: the fast recipe under the parity pilot (docs/robust_training.md)
FAST_RECIPE = "sparse_fast"


def epoch_seconds(
    cfg,
    batches: list,
    regime: str,
    steps: int,
    repeats: int,
    extra: list[str] = (),
    first: dict | None = None,
) -> float:
    """Median over `repeats` passes of one training epoch (training_step + backward + optimizer step)
    over `batches`: a benign LSTM epoch lasts a tenth of a second, so one pass is mostly noise. `first`
    (a dict) receives the first pass's seconds under "seconds"."""
    extra = [*([f"regime.attack_steps={steps}"] if regime == "adversarial" else []), *extra]
    rcfg = config([*cfg, f"regime={regime}", *extra])
    L.seed_everything(0)
    module = build_module(rcfg, None)
    if first is not None and hasattr(module.regime, "attacks_batch"):
        first["attacked"] = sum(module.regime.attacks_batch((0, i, 0)) for i in range(len(batches)))
    module.train()
    optimizer = torch.optim.Adam(module.predictor.parameters(), lr=1e-3)

    def step(i: int, batch) -> None:
        optimizer.zero_grad(set_to_none=True)
        module.training_step(batch, i).backward()
        optimizer.step()

    step(0, batches[0])  # warm-up
    passes = []
    for _ in range(repeats):
        start = time.perf_counter()
        for i, batch in enumerate(batches):
            step(i, batch)
        passes.append(time.perf_counter() - start)
    if first is not None:
        first["seconds"] = passes[0]
    return statistics.median(passes)


def mean_ms(fn, repeats: int = 3) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1e3 * (time.perf_counter() - start) / repeats


def breakdown(cfg, batch, steps: int) -> dict[str, float]:
    """Per-batch costs of a training step, the attack's fixed part, a PGD step and the predictor alone."""
    L.seed_everything(0)
    module = build_module(cfg, None)
    predictor = module.predictor.train()
    optimizer = torch.optim.Adam(predictor.parameters(), lr=1e-3)

    def train_step() -> None:
        optimizer.zero_grad(set_to_none=True)
        predictor.loss(batch)["loss"].backward()
        optimizer.step()

    attack = module.regime.attack  # the training attack as the regime runs it (attack_iterate, default last)
    fixed = mean_ms(lambda: with_steps(attack, 0, "steps")(predictor, batch))
    full = mean_ms(lambda: with_steps(attack, steps, "steps")(predictor, batch))
    hist = batch.hist.clone().requires_grad_(True)

    def fwd_input_bwd() -> None:
        out = predictor(batch.replace(hist=hist), num_samples=module.num_samples).samples
        torch.autograd.grad(out.sum(), hist)

    with attack_mode(predictor, 0):
        floor = mean_ms(fwd_input_bwd)
    return {
        "train_step_ms": mean_ms(train_step),
        "attack_fixed_ms": fixed,
        "attack_step_ms": (full - fixed) / max(steps, 1),
        "predictor_fwd_input_bwd_ms": floor,
        "attack_iterate": attack.iterate,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="lstm")
    parser.add_argument("--data", default="synthetic", choices=("synthetic", "nuscenes"))
    parser.add_argument("--steps", type=int, default=10, help="K, PGD steps of the training attack")
    parser.add_argument("--num-train", type=int, default=256, help="generator scenes in the epoch")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--precompute-chunk", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5, help="epoch passes per regime (median)")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument(
        "--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS), help="variants to time"
    )
    parser.add_argument("--no-augment", action="store_true", help="skip the augmentation regime and timings")
    args = parser.parse_args()

    if args.data == "nuscenes":
        data = ["data=nuscenes", "data.train_split=train:fit", "data.test_split=val"]
        data += ["model.node_types=[VEHICLE]"] if args.model == "trajectron" else []
    else:
        data = [f"data.num_train={args.num_train}"]
    base = [
        f"model={args.model}",
        *data,
        f"data.batch_size={args.batch}",
        "regime.val_attacks=[]",
        "regime.selection=clean",  # no validation attacks here (only training steps are timed)
    ]
    cfg = config(base)
    dm = datamodule_from_config(cfg.data, cfg.paths.cache_dir)
    ds = dm.dataset("train")
    records = list(range(min(args.num_train, len(ds))))
    batches = [ds.collate(records[i : i + args.batch]) for i in range(0, len(records), args.batch)]
    regimes = ("benign", "adversarial") if args.no_augment else ("benign", "adversarial", "augment")
    first_pass: dict = {}
    seconds = {
        regime: epoch_seconds(
            base,
            batches,
            regime,
            args.steps,
            args.repeats,
            first=first_pass if regime == "adversarial" else None,
        )
        for regime in regimes
    }
    variant_runs = {name: {} for name in args.variants}
    variants = {
        name: epoch_seconds(
            base, batches, "adversarial", args.steps, args.repeats, overrides, variant_runs[name]
        )
        for name, overrides in VARIANTS.items()
        if name in args.variants
    }

    augment: dict[str, float] = {}
    if not args.no_augment:
        regime = build_regime(config([*base, "regime=augment"]), None)

        def augment_all(chunks: list) -> float:
            start = time.perf_counter()
            for i, batch in enumerate(chunks):
                g = torch.Generator().manual_seed(derive_seed(0, AUGMENT, i))
                regime.augmenter(batch, regime.aug_prob, g)
            return time.perf_counter() - start

        chunks = DataLoader(ds, batch_size=args.precompute_chunk, shuffle=False, collate_fn=ds.collate)
        augment = {
            "augment_on_the_fly_s": augment_all(batches),
            "augment_precompute_s": augment_all(list(chunks)),
        }

    costs = breakdown(cfg, batches[0], args.steps)
    k = args.steps
    target = (2 * k + 3) / 3
    ratio = seconds["adversarial"] / seconds["benign"]
    floor = costs["predictor_fwd_input_bwd_ms"] / costs["train_step_ms"]
    result = {
        "benchmark": "robust_training_epoch",
        "model": args.model,
        "data": args.data,
        "parameters": sum(p.numel() for p in build_module(cfg, None).predictor.parameters()),
        "scenes": len(ds),
        "batch_scenes": args.batch,
        "batches": len(batches),
        "epoch_repeats": args.repeats,
        "attack": "advdo_opt_init",
        "attack_steps": k,
        "device": f"cpu ({cpu_model()})",
        "torch_threads": torch.get_num_threads(),
        "benign_epoch_s": seconds["benign"],
        "adversarial_epoch_s": seconds["adversarial"],
        "adversarial_over_benign": ratio,
        "adversarial_first_pass_over_benign": first_pass["seconds"] / seconds["benign"],
        "target_adversarial_over_benign": target,
        "meets_target": ratio <= target,
        **{f"{name}_epoch_s": s for name, s in variants.items()},
        **{f"{name}_over_benign": s / seconds["benign"] for name, s in variants.items()},
        **{f"{name}_overrides": " ".join(VARIANTS[name]) for name in variants},
        **{f"{name}_attacked_batches": run["attacked"] for name, run in variant_runs.items()},
        **(
            {"fast_recipe": FAST_RECIPE, "fast_over_benign": variants[FAST_RECIPE] / seconds["benign"]}
            if FAST_RECIPE in variants
            else {}
        ),
        **costs,
        "attack_step_over_train_step": costs["attack_step_ms"] / costs["train_step_ms"],
        "predictor_floor_over_train_step": floor,
        "floor_adversarial_over_benign": 1 + k * floor,
        "floor_meets_target": 1 + k * floor <= target,
        **augment,
    }
    emit_json(result, args.out)


if __name__ == "__main__":
    main()
