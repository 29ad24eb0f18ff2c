"""The paper's Table C from a multirun of the robust-training experiments: Markdown + JSON.

python -m benchmarks.table_c <multirun dir> [--attacks none search advdo_opt_init] [--steps N]
                             [--max-batches N] [--out DIR]

e.g. after `python train.py -m experiment=benign,rob_search,rob_ours [model=... data=...]`. Every job dir
of the multirun (with .hydra/config.yaml and checkpoints/) is one model: its best checkpoint (the
ModelCheckpoint's best_model_path, else last.ckpt) is evaluated on its own data config's test split
under each attack with `trainers.robustness.evaluate_attacks` (the paper's settings, 30 steps, unless
--steps). Rows are model x attack; columns minADE_K / minFDE_K / MR_K / ORR_K over the attacked scenes,
with the difference to the Benign model under the same attack in brackets (the paper's layout). Jobs
are grouped by (model, data); the Benign model of a group is the job whose regime is benign.
Writes table_c.md and table_c.json into --out (default: the multirun dir).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from data.datamodule import datamodule_from_config
from trainers.module import load_predictor
from trainers.regimes import build_attacks, with_steps
from trainers.robustness import evaluate_attacks

log = logging.getLogger(__name__)
ATTACKS = ("none", "search", "advdo_opt_init")
COLUMNS = ("minADE", "minFDE", "MR", "ORR")
PERCENT = ("MR", "ORR")


def job_dirs(multirun: Path) -> list[Path]:
    jobs = [p for p in multirun.iterdir() if (p / ".hydra" / "config.yaml").is_file()]
    if not jobs:
        raise FileNotFoundError(f"{multirun}: no job dirs with .hydra/config.yaml (is it a multirun dir?)")
    return sorted(jobs, key=lambda p: (len(p.name), p.name))


def best_checkpoint(job: Path) -> Path:
    """The ModelCheckpoint's best model (recorded in last.ckpt), else last.ckpt."""
    last = job / "checkpoints" / "last.ckpt"
    if not last.is_file():
        raise FileNotFoundError(f"{job}: no checkpoints/last.ckpt (was the job run with callbacks=none?)")
    state = torch.load(last, map_location="cpu", weights_only=False)
    for key, value in state.get("callbacks", {}).items():
        best = value.get("best_model_path") if key.startswith("ModelCheckpoint") else None
        if best and Path(best).is_file():
            return Path(best)
        if best and (job / "checkpoints" / Path(best).name).is_file():  # the multirun dir was moved
            return job / "checkpoints" / Path(best).name
    return last


def job_config(job: Path) -> DictConfig:
    """The job's composed config (the hydra node and run-dir paths are not needed here)."""
    cfg = OmegaConf.load(job / ".hydra" / "config.yaml")
    cfg.paths.output_dir = str(job)
    return cfg


def label_of(cfg: DictConfig, job: Path) -> str:
    return cfg.get("label") or f"{cfg.regime._target_.rsplit('.', 1)[-1]} ({job.name})"


def evaluate_job(job: Path, attacks: list[str], steps: int | None, max_batches: int | None) -> dict:
    cfg = job_config(job)
    ckpt = best_checkpoint(job)
    predictor, _ = load_predictor(ckpt)
    datamodule = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=cfg.get("seed") or 0)
    built = build_attacks(attacks, datamodule, cfg.data, cfg.paths.cache_dir)
    built = {n: with_steps(a, steps, "--steps") if hasattr(a, "steps") else a for n, a in built.items()}
    results = evaluate_attacks(
        predictor,
        datamodule.test_dataloader(),
        built,
        cfg.data.num_samples,
        max_batches=max_batches,
        progress=False,
        seed=cfg.get("seed") or 0,
    )
    return {
        "job": job.name,
        "label": label_of(cfg, job),
        "regime": cfg.regime._target_.rsplit(".", 1)[-1].lower(),
        "model": cfg.model._target_.rsplit(".", 1)[-1],
        "data": cfg.data.name,
        "num_samples": cfg.data.num_samples,
        "checkpoint": str(ckpt),
        "results": results,
    }


def cell(metric: str, value: float | None, reference: float | None) -> str:
    if value is None:
        return "-"
    scale, unit = (100.0, " %") if metric in PERCENT else (1.0, "")
    text = f"{scale * value:.1f}{unit}" if unit else f"{value:.2f}"
    if reference is None:
        return text
    diff = scale * (value - reference)
    return f"{text} ({diff:+.1f}{unit})" if unit else f"{text} ({diff:+.2f})"


def table(jobs: list[dict]) -> str:
    """Markdown: one block per (model, data) group, rows model x attack, brackets vs the Benign model."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for job in jobs:
        groups.setdefault((job["model"], job["data"]), []).append(job)
    parts = []
    for (model, data), members in groups.items():
        k = members[0]["num_samples"]
        benign = next((j for j in members if j["regime"] == "benign"), None)
        keys = [f"{c}_{k}" for c in COLUMNS]
        lines = [
            f"### {model} on {data}",
            "",
            "| model | attack | " + " | ".join(keys) + " |",
            "|---|---|" + "---:|" * len(keys),
        ]
        for job in sorted(members, key=lambda j: j is not benign):
            for attack, metrics in job["results"].items():
                ref = None if benign is None or job is benign else benign["results"].get(attack, {})
                cells = [
                    cell(c, metrics.get(key), None if ref is None else ref.get(key))
                    for c, key in zip(COLUMNS, keys, strict=True)
                ]
                lines.append(f"| {job['label']} | {attack} | " + " | ".join(cells) + " |")
        if benign is None:
            lines += ["", "(no benign job in this group: no differences in brackets)"]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("multirun", type=Path)
    parser.add_argument("--attacks", nargs="+", default=list(ATTACKS), help="conf/attack names")
    parser.add_argument("--steps", type=int, default=None, help="PGD steps (default: the attacks' own)")
    parser.add_argument("--max-batches", type=int, default=None, help="only the first test batches")
    parser.add_argument("--out", type=Path, default=None, help="output dir (default: the multirun dir)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)

    jobs = [evaluate_job(job, args.attacks, args.steps, args.max_batches) for job in job_dirs(args.multirun)]
    out = args.out or args.multirun
    out.mkdir(parents=True, exist_ok=True)
    text = (
        f"# Table C: adversarial training (test split, attacks {', '.join(args.attacks)}, "
        f"{args.steps or 'their own'} steps; attacked scenes; brackets: difference to the Benign model)\n\n"
        + table(jobs)
    )
    (out / "table_c.md").write_text(text)
    (out / "table_c.json").write_text(json.dumps(jobs, indent=2, sort_keys=True))
    print(text)
    print(f"written: {out / 'table_c.md'}, {out / 'table_c.json'}")


if __name__ == "__main__":
    main()
