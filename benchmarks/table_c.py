"""The paper's Table C from a multirun of the robust-training experiments: Markdown + JSON.

python -m benchmarks.table_c <multirun dir> [--attacks none search advdo_opt_init [adaptive]] [--steps N]
                             [--max-batches N] [--subset-attacks adaptive] [--subset-batches 36]
                             [--out DIR]

e.g. after `python train.py -m experiment=benign,rob_search,rob_ours [model=... data=...]`. Every job dir
of the multirun (with .hydra/config.yaml and checkpoints/) is one model: its best checkpoint (the
ModelCheckpoint's best_model_path, else last.ckpt) is evaluated on its own data config's test split
under each attack with `trainers.robustness.evaluate_attacks` (the paper's settings, 30 steps, unless
--steps). Jobs are grouped by their resolved model + data configs (a short hash, `group_key`); the
Benign row of a group is the label whose regime is benign. Jobs with the same label in a group are seeds
of one row: each cell is the mean ± the 95 % confidence half-width (Student t) over them, with the
difference to the Benign row's mean under the same attack in brackets (the paper's layout) and a * where
Welch's two-sided t-test gives p < 0.05. Columns minADE_K / minFDE_K / MR_K / ORR_K over the attacked
scenes.
The adaptive evaluation (`--attacks ... adaptive`, ~40 paper-setting attacks per batch) runs on the
first --subset-batches test batches only (36: about 510 attacked nuScenes val scenes), the others on the
whole split (or --max-batches). Writes table_c.md and table_c.json into --out (default: the multirun dir).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf
from scipy import stats as scipy_stats

from data.datamodule import datamodule_from_config
from models.checkpoint import exit_on_checkpoint_error, load_checkpoint
from trainers.module import load_predictor
from trainers.regimes import build_attacks, with_steps
from trainers.robustness import evaluate_attacks

log = logging.getLogger(__name__)
ATTACKS = ("none", "search", "advdo_opt_init")
COLUMNS = ("minADE", "minFDE", "MR", "ORR")
PERCENT = ("MR", "ORR")
LOADER_ONLY = ("num_workers", "eval_batch_size")  # data keys that change neither training nor the split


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
    state = load_checkpoint(last, key=f"multirun job {job.name}")
    for key, value in (state.get("callbacks") or {}).items():
        monitored = key.startswith("ModelCheckpoint") and value.get("monitor")  # not last.ckpt's own
        best = value.get("best_model_path") if monitored else None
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


def evaluate_job(
    job: Path,
    attacks: list[str],
    steps: int | None,
    max_batches: int | None,
    subset_attacks: tuple[str, ...] = (),
    subset_batches: int | None = None,
) -> dict:
    """The job's best checkpoint under `attacks` (first `max_batches` test batches); the attacks named in
    `subset_attacks` (the costly adaptive evaluation) on the first `subset_batches` batches only."""
    cfg = job_config(job)
    ckpt = best_checkpoint(job)
    predictor, _ = load_predictor(ckpt, key=f"multirun job {job.name}")
    datamodule = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=cfg.get("seed") or 0)
    built = build_attacks(attacks, datamodule, cfg.data, cfg.paths.cache_dir, key="--attacks")
    built = {n: with_steps(a, steps, "--steps") if hasattr(a, "steps") else a for n, a in built.items()}
    results = {}
    for names, batches in (
        ([n for n in built if n not in subset_attacks], max_batches),
        ([n for n in built if n in subset_attacks], subset_batches),
    ):
        if names:
            results.update(
                evaluate_attacks(
                    predictor,
                    datamodule.test_dataloader(),
                    {n: built[n] for n in names},
                    cfg.data.num_samples,
                    max_batches=batches,
                    progress=False,
                    seed=cfg.get("seed") or 0,
                )
            )
    results = {name: results[name] for name in built}
    return {
        "job": job.name,
        "label": label_of(cfg, job),
        "regime": cfg.regime._target_.rsplit(".", 1)[-1].lower(),
        "model": cfg.model._target_.rsplit(".", 1)[-1],
        "data": cfg.data.name,
        "group": group_key(cfg),
        "seed": cfg.get("seed") or 0,
        "num_samples": cfg.data.num_samples,
        "checkpoint": str(ckpt),
        "results": results,
    }


def group_key(cfg: DictConfig) -> str:
    """Jobs compare only when their resolved model and data configs are equal (a short hash of both;
    loader-only keys left out): agentformer vs agentformer_small, or map vs no map, are separate groups."""
    data = OmegaConf.to_container(cfg.data, resolve=True)
    for key in LOADER_ONLY:
        data.pop(key, None)
    model = OmegaConf.to_container(cfg.model, resolve=True)
    text = json.dumps({"model": model, "data": data}, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:8]


def stats(values: list[float]) -> dict[str, float]:
    """Mean, 95 % confidence half-width (Student t, n - 1 degrees of freedom; 0 for one value), n."""
    n = len(values)
    mean = float(np.mean(values))
    half = float(scipy_stats.t.ppf(0.975, n - 1) * np.std(values, ddof=1) / np.sqrt(n)) if n > 1 else 0.0
    return {"mean": mean, "ci95": half, "n": n}


def welch_p(a: list[float], b: list[float]) -> float | None:
    """Two-sided Welch t-test p-value of mean(a) != mean(b); None below 2 values each or without spread."""
    if len(a) < 2 or len(b) < 2 or (np.ptp(a) == 0 and np.ptp(b) == 0):
        return None
    return float(scipy_stats.ttest_ind(a, b, equal_var=False).pvalue)


def aggregate(jobs: list[dict]) -> dict:
    """{group: {label: {attack: {metric: stats + diff / p vs Benign}}}} over the seeds of each row."""
    groups: dict[str, dict[str, list[dict]]] = {}
    for job in jobs:
        group = job.get("group") or f"{job['model']}/{job['data']}"
        groups.setdefault(group, {}).setdefault(job["label"], []).append(job)
    out: dict = {}
    for group, rows in groups.items():
        benign = next((label for label, js in rows.items() if js[0]["regime"] == "benign"), None)
        out[group] = {}
        for label, members in rows.items():
            cells: dict = {}
            for attack in members[0]["results"]:
                cells[attack] = {}
                for key in members[0]["results"][attack]:
                    values = [
                        m["results"][attack][key] for m in members if key in m["results"].get(attack, {})
                    ]
                    entry = {**stats(values), "values": values}
                    if benign is not None and label != benign:
                        ref = [m["results"].get(attack, {}).get(key) for m in rows[benign]]
                        ref = [v for v in ref if v is not None]
                        if ref:
                            entry["diff"] = entry["mean"] - float(np.mean(ref))
                            entry["p_value"] = welch_p(values, ref)
                    cells[attack][key] = entry
            out[group][label] = {"cells": cells, "seeds": sorted(m.get("seed", 0) for m in members)}
        out[group]["_benign"] = benign
    return out


def cell(metric: str, entry: dict | None) -> str:
    """'mean[ ± ci95] (diff vs Benign[, * if p < 0.05])' in metres or percent."""
    if entry is None:
        return "-"
    scale, unit = (100.0, " %") if metric in PERCENT else (1.0, "")
    digits = 1 if unit else 2
    text = f"{scale * entry['mean']:.{digits}f}"
    if entry["n"] > 1:
        text += f" ± {scale * entry['ci95']:.{digits}f}"
    text += unit
    if "diff" in entry:
        star = "*" if entry.get("p_value") is not None and entry["p_value"] < 0.05 else ""
        text += f" ({scale * entry['diff']:+.{digits}f}{unit}{star})"
    return text


def table(jobs: list[dict]) -> str:
    """Markdown: one block per model + data config group, rows label x attack over the label's seeds
    (mean ± 95 % CI), brackets: difference to the Benign row's mean, * where Welch's p < 0.05."""
    summary = aggregate(jobs)
    first = {}
    for job in jobs:
        first.setdefault(job.get("group") or f"{job['model']}/{job['data']}", job)
    parts = []
    for group, rows in summary.items():
        head = first[group]
        k = head["num_samples"]
        benign = rows["_benign"]
        keys = [f"{c}_{k}" for c in COLUMNS]
        lines = [
            f"### {head['model']} on {head['data']} (config {group})",
            "",
            "| model | seeds | attack | " + " | ".join(keys) + " |",
            "|---|---:|---|" + "---:|" * len(keys),
        ]
        labels = sorted((label for label in rows if label != "_benign"), key=lambda lb: lb != benign)
        for label in labels:
            row = rows[label]
            for attack, metrics in row["cells"].items():
                cells = [cell(c, metrics.get(key)) for c, key in zip(COLUMNS, keys, strict=True)]
                lines.append(f"| {label} | {len(row['seeds'])} | {attack} | " + " | ".join(cells) + " |")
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
    parser.add_argument(
        "--subset-attacks", nargs="*", default=["adaptive"], help="attacks run on --subset-batches only"
    )
    parser.add_argument(
        "--subset-batches", type=int, default=36, help="first test batches of the subset attacks"
    )
    parser.add_argument("--out", type=Path, default=None, help="output dir (default: the multirun dir)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)

    with exit_on_checkpoint_error():  # one line naming the file, no traceback
        jobs = [
            evaluate_job(
                job,
                args.attacks,
                args.steps,
                args.max_batches,
                tuple(args.subset_attacks),
                args.subset_batches,
            )
            for job in job_dirs(args.multirun)
        ]
    out = args.out or args.multirun
    out.mkdir(parents=True, exist_ok=True)
    text = (
        f"# Table C: adversarial training (test split, attacks {', '.join(args.attacks)}, "
        f"{args.steps or 'their own'} steps; attacked scenes; brackets: difference to the Benign model)\n\n"
        + table(jobs)
    )
    (out / "table_c.md").write_text(text)
    summary = {"jobs": jobs, "aggregate": aggregate(jobs)}
    (out / "table_c.json").write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
    print(text)
    print(f"written: {out / 'table_c.md'}, {out / 'table_c.json'}")


if __name__ == "__main__":
    main()
