"""How much the training attack raises the training loss: clean vs adversarial loss terms; JSON.

python -m benchmarks.training_attack                     # the LSTM on the generator (untrained)
python -m benchmarks.training_attack --victim agentformer_small_dlow_nuscenes_map_joint --batches 3 \
    --batch 16 --steps 10 --step-scale 1 3
python -m benchmarks.training_attack --victim <v> --init-ckpt <grid>/<v>/<row>/seed0/weights.ckpt  # a row

A robust fine-tuning that does not move the model has three suspects: examples too weak to matter to the
loss, an optimisation that does not follow them, or a fit to the training records that does not carry
over to other records. This separates them: the release's ratio for the first, a row's own weights
(--init-ckpt) against its Benign control's on the training records for the second, the same on
validation records (--split val) for the third. For a `--victim` (a
conf/victim option: its release as `init_ckpt`, its train:fit split) it builds the Rob-ours regime of
`train.py victim=<victim> experiment=rob_ours` and, in training mode as a training step runs, computes
on the first --batches x --batch records of the training split (unshuffled, no rotation augmentation)
every term of the predictor's loss on the clean batch and on the training attack's batch (or, with
`--split val`, on the first records of the victim's validation split, which no row trained on), under the
same seed so that the latent draws and dropout masks match. Per PGD step count (--steps) and step-size scale
(--step-scale: the attack's acc_step and curvature_step times s), it reports each term's mean over the
batches, clean and adversarial, their ratio, and the batches' attacked scenes. Without --victim the
same runs on the default config (the LSTM on the generator, untrained).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import lightning as L
import torch

from benchmarks.report import cpu_model, emit_json
from benchmarks.robust_training import CONF, config
from data.datamodule import datamodule_from_config
from train import build_module, init_weights


def loss_terms(module, batch, seed: int) -> dict[str, float]:
    torch.manual_seed(seed)
    with torch.no_grad():
        return {k: float(v) for k, v in module.predictor.loss(batch).items()}


def attack_batch(module, batch, index: int):
    """The training attack's result on `batch` as training step `index` runs it, and its adversarial batch
    detached from the attack's graph (the examples a training step fits)."""
    result = module.regime.step_attack((0, index, 0))(module.predictor, batch)
    adv = result.batch
    return result, adv.replace(hist=adv.hist.detach(), heading=adv.heading.detach())


def records(dataset, start: int, size: int):
    """The collated records start .. start + size - 1 of `dataset` (fewer at its end), unshuffled."""
    return dataset.collate([dataset[j] for j in range(start, min(start + size, len(dataset)))])


def grad_norm_blocks(predictor: torch.nn.Module) -> dict[str, float]:
    """The gradient's L2 norm per top-level block of `predictor`. A ModuleDict / ModuleList (e.g.
    Trajectron++'s per-node-type models) and a wrapped predictor (DLow's stage-1 `predictor`) are split
    into their entries, which are the blocks."""
    squares: dict[str, float] = {}
    for p in predictor.parameters(recurse=False):
        if p.grad is not None:
            squares["(own)"] = squares.get("(own)", 0.0) + float(p.grad.norm()) ** 2
    for name, child in predictor.named_children():
        container = name == "predictor" or isinstance(child, (torch.nn.ModuleDict, torch.nn.ModuleList))
        parts = child.named_children() if container else [("", child)]
        for part, block in parts:
            key = f"{name}.{part}" if part else name
            for p in block.parameters():
                if p.grad is not None:
                    squares[key] = squares.get(key, 0.0) + float(p.grad.norm()) ** 2
    return {k: v**0.5 for k, v in sorted(squares.items())}


def build(overrides: list[str], datamodule, steps: int, scale: float = 1.0):
    """The Rob-ours module of `overrides` with a `steps`-step training attack at `scale` x its step sizes,
    from the same initial weights every time, in training mode."""
    cfg = config([*overrides, "experiment=rob_ours", f"regime.attack_steps={steps}"])
    cfg.attack.acc_step = float(cfg.attack.acc_step) * scale
    cfg.attack.curvature_step = float(cfg.attack.curvature_step) * scale
    L.seed_everything(0)  # the same initial weights for every run (without a release to start from)
    module = build_module(cfg, datamodule)
    if cfg.get("init_ckpt"):
        init_weights(module, cfg.init_ckpt, data_cfg=cfg.data)
    return cfg, module.train()


def measure(
    overrides: list[str], datamodule, batches: int, steps: int, scale: float, split: str = "train"
) -> dict:
    """Clean and adversarial loss terms of the training attack with `steps` PGD steps at `scale` x its
    step sizes, over the first `batches` batches of `datamodule`'s `split` (built from `overrides`)."""
    cfg, module = build(overrides, datamodule, steps, scale)
    dataset = datamodule.dataset(split)
    size = cfg.data.batch_size
    clean: dict[str, float] = {}
    adversarial: dict[str, float] = {}
    attacked = scenes = 0
    for i in range(batches):
        batch = records(dataset, i * size, size)
        result, adv_batch = attack_batch(module, batch, i)
        for totals, b in ((clean, batch), (adversarial, adv_batch)):
            for name, value in loss_terms(module, b, seed=i).items():
                totals[name] = totals.get(name, 0.0) + value / batches
        attacked += int(result.attacked.sum())
        scenes += batch.batch_size
    return {
        "split": split,
        "steps": steps,
        "step_scale": scale,
        "attacked_scenes": attacked,
        "scenes": scenes,
        "clean": clean,
        "adversarial": adversarial,
        "adversarial_over_clean": {k: adversarial[k] / clean[k] for k in clean if clean[k] != 0},
    }


def fit_one_batch(overrides: list[str], datamodule, steps: int, fit_steps: int, split: str = "train") -> dict:
    """Can the model fit its examples at all? Fine-tunes on the first batch's training-attack examples,
    held fixed, for `fit_steps` steps with the victim's optimiser and gradient clipping, and reports the
    loss on those examples and on the clean batch every 10 steps (seeded draws), and the first step's
    gradient norm per top-level block of the predictor (where the gradient of the perturbed history goes)."""
    cfg, module = build(overrides, datamodule, steps)
    dataset = datamodule.dataset(split)
    batch = records(dataset, 0, cfg.data.batch_size)
    result, adv = attack_batch(module, batch, 0)
    optimizer = module.configure_optimizers()
    optimizer = optimizer["optimizer"] if isinstance(optimizer, dict) else optimizer
    params = [p for group in optimizer.param_groups for p in group["params"]]
    clip = cfg.trainer.get("gradient_clip_val")
    by_value = cfg.trainer.get("gradient_clip_algorithm") == "value"
    trace: dict[str, list] = {"step": [], "adversarial": [], "clean": []}
    grad_norms: dict[str, float] = {}
    for step in range(fit_steps + 1):
        if step % 10 == 0 or step == fit_steps:
            trace["step"].append(step)
            trace["adversarial"].append(loss_terms(module, adv, seed=10_000)["loss"])
            trace["clean"].append(loss_terms(module, batch, seed=10_000)["loss"])
        if step == fit_steps:
            break
        torch.manual_seed(step)
        optimizer.zero_grad()
        module.predictor.loss(adv)["loss"].backward()
        if step == 0:
            grad_norms = grad_norm_blocks(module.predictor)
        if clip:
            if by_value:
                torch.nn.utils.clip_grad_value_(params, float(clip))
            else:
                torch.nn.utils.clip_grad_norm_(params, float(clip))
        optimizer.step()
    return {
        "steps": steps,
        "fit_steps": fit_steps,
        "attacked_scenes": int(result.attacked.sum()),
        "scenes": batch.batch_size,
        "trace": trace,
        "first_step_grad_norm": grad_norms,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--victim", default=None, help="a conf/victim option (its release and train:fit)")
    parser.add_argument(
        "--init-ckpt",
        default=None,
        help="weights to measure instead of the victim's release, e.g. a grid job's weights.ckpt: does a "
        "robust row's adversarial training loss fall below its Benign control's on the same batches?",
    )
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--batch", type=int, default=16, help="scenes per batch")
    parser.add_argument("--steps", type=int, nargs="+", default=[10], help="PGD steps of the training attack")
    parser.add_argument("--step-scale", type=float, nargs="+", default=[1.0], help="x its step sizes")
    parser.add_argument(
        "--split",
        choices=["train", "val"],
        default="train",
        help="train: the records the rows trained on; val: the victim's validation split (train:tune for "
        "the grid's victims), records no row trained on",
    )
    parser.add_argument(
        "--fit-steps",
        type=int,
        default=0,
        help="also fine-tune on the first batch's examples (first --steps value), held fixed, for this many "
        "steps: can the model fit its adversarial examples at all?",
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args(argv)
    if args.victim is not None and not (CONF / "victim" / f"{args.victim}.yaml").is_file():
        options = sorted(p.stem for p in (CONF / "victim").glob("*.yaml"))
        raise SystemExit(f"--victim {args.victim!r}: no conf/victim/{args.victim}.yaml; options: {options}")
    overrides = [*([f"victim={args.victim}"] if args.victim else []), f"data.batch_size={args.batch}"]
    if args.init_ckpt is not None:
        if not Path(args.init_ckpt).is_file():
            raise SystemExit(f"--init-ckpt {args.init_ckpt!r}: no such file")
        overrides.append(f"init_ckpt='{Path(args.init_ckpt).resolve()}'")
    base = config([*overrides, "experiment=rob_ours"])  # the runs differ in the attack only: load data once
    datamodule = datamodule_from_config(base.data, base.paths.cache_dir, seed=0)
    runs = [
        measure(overrides, datamodule, args.batches, k, s, args.split)
        for k in args.steps
        for s in args.step_scale
    ]
    fit = (
        fit_one_batch(overrides, datamodule, args.steps[0], args.fit_steps, args.split)
        if args.fit_steps
        else None
    )
    result = {
        "victim": args.victim or "default (LSTM, generator)",
        "init_ckpt": args.init_ckpt,
        "split": args.split,
        "batches": args.batches,
        "batch": args.batch,
        "runs": runs,
        "fit": fit,
        "torch": torch.__version__,
        "machine": cpu_model(),
        "threads": torch.get_num_threads(),
    }
    emit_json(result, args.out)
    return result


if __name__ == "__main__":
    main()
