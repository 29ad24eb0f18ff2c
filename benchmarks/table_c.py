"""The paper's Table C from a multirun of the robust-training experiments: Markdown + JSON.

python -m benchmarks.table_c <multirun dir> [--attacks none search advdo_opt_init [adaptive]] [--steps N]
                             [--max-batches N] [--subset-attacks adaptive] [--subset-stride 8]
                             [--out DIR]

e.g. after `python train.py -m experiment=benign,rob_search,rob_ours [model=... data=...]`. Every job dir
of the multirun (with .hydra/config.yaml and checkpoints/) is one model: its best checkpoint (the
ModelCheckpoint's best_model_path, else last.ckpt) is evaluated on its own data config's test split
under each attack with `trainers.robustness.evaluate_attacks` (the paper's settings, 30 steps, unless
--steps), with per-scene records. Jobs are grouped by their resolved model + data configs (a short hash,
`group_key`); the Benign row of a group is the label whose regime is benign. Jobs with the same label in
a group are seeds of one row: each cell is the mean over them with its 95 % CI by a bootstrap over
**scenes** (`trainers.bootstrap`: every seed's records resampled with the same scene draws, so frames of
one scene are never treated as independent), and in brackets the difference to the Benign row's mean
under the same attack, paired over the same scenes, with a * where its CI excludes 0. Columns minADE_K /
minFDE_K / MR_K / ORR_K over the attacked scenes. A metric without records (a multi-frame attack) gets
the mean over seeds only.
The adaptive evaluation (`--attacks ... adaptive`, ~40 paper-setting attacks per batch) runs on every
--subset-stride-th record of each scene of the test split (8: nuScenes val's 579 records of all 185
scenes, as `benchmarks.robust_grid`'s adaptive rows), the others on the whole split (or --max-batches).
Writes table_c.md and table_c.json into --out (default: the multirun dir). For Table C of a released
predictor use `benchmarks.robust_grid` (a strided subset of every scene for every attack).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from data.datamodule import datamodule_from_config
from models.checkpoint import exit_on_checkpoint_error, last_checkpoint, load_checkpoint
from trainers import bootstrap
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
    last = last_checkpoint(job)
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
    subset_stride: int = 8,
) -> dict:
    """The job's best checkpoint under `attacks` (first `max_batches` test batches), with per-scene records;
    the attacks named in `subset_attacks` (the costly adaptive evaluation) on every `subset_stride`-th
    record of each scene of the test split (all its scenes, not the first batches' few)."""
    if not isinstance(subset_stride, int) or subset_stride < 1:
        raise ValueError(f"--subset-stride must be an integer >= 1, got {subset_stride!r}")
    cfg = job_config(job)
    ckpt = best_checkpoint(job)
    predictor, _ = load_predictor(ckpt, key=f"multirun job {job.name}")
    seed = cfg.get("seed") or 0
    datamodule = datamodule_from_config(cfg.data, cfg.paths.cache_dir, seed=seed)
    # strided twice = every (a * b)-th record of each scene: the ranks are per scene (loaded when used)
    thinned = OmegaConf.merge(cfg.data, {"test_stride": cfg.data.get("test_stride", 1) * subset_stride})
    subset_data = datamodule_from_config(thinned, cfg.paths.cache_dir, seed=seed)
    built = build_attacks(attacks, datamodule, cfg.data, cfg.paths.cache_dir, key="--attacks")
    built = {n: with_steps(a, steps, "--steps") if hasattr(a, "steps") else a for n, a in built.items()}
    results: dict = {}
    records: dict[str, dict[str, list]] = {}
    for names, data, batches in (
        ([n for n in built if n not in subset_attacks], datamodule, max_batches),
        ([n for n in built if n in subset_attacks], subset_data, None),
    ):
        if names:
            results.update(
                evaluate_attacks(
                    predictor,
                    data.test_dataloader(),
                    {n: built[n] for n in names},
                    cfg.data.num_samples,
                    max_batches=batches,
                    progress=False,
                    seed=seed,
                    records=records,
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
        "records": records,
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


def seed_spread(values: list[float]) -> dict[str, float]:
    """Mean, standard deviation over seeds (0 for one), n."""
    n = len(values)
    return {
        "mean": float(np.mean(values)),
        "seed_sd": float(np.std(values, ddof=1)) if n > 1 else 0.0,
        "n": n,
    }


def _seed_mean(*means: np.ndarray) -> np.ndarray:
    return np.mean(np.stack(means), axis=0)


def scene_intervals(
    members: list[dict], reference: list[dict] | None, attack: str, key: str, replicates: int
) -> dict:
    """The seeds' mean of `key` under `attack` with its scene-bootstrap CI (lo, hi, scenes) and, against
    `reference`'s seeds, the paired difference (diff, diff_lo, diff_hi). Where a job has no records of it
    or the seeds scored different scenes: {}; where only Benign scored other scenes: no paired interval."""
    parts = [m.get("records", {}).get(attack) for m in members]
    if not all(p and key in p for p in parts):
        return {}
    try:
        ci = bootstrap.bootstrap(parts, _seed_mean, key, replicates=replicates)
    except ValueError as error:  # the seeds scored different scenes
        log.warning("%s / %s: %s", attack, key, error)
        return {}
    out = {"mean": ci["value"], "lo": ci["lo"], "hi": ci["hi"], "scenes": ci["scenes"]}
    ref = [m.get("records", {}).get(attack) for m in reference or []]
    if ref and all(r and key in r for r in ref):
        n = len(parts)
        try:
            diff = bootstrap.bootstrap(
                [*parts, *ref], lambda *m: _seed_mean(*m[:n]) - _seed_mean(*m[n:]), key, replicates=replicates
            )
        except ValueError as error:  # Benign scored other scenes: no paired interval
            log.warning("%s / %s against Benign: %s", attack, key, error)
            return out
        out |= {"diff": diff["value"], "diff_lo": diff["lo"], "diff_hi": diff["hi"]}
    return out


def aggregate(jobs: list[dict], replicates: int = bootstrap.DEFAULT_REPLICATES) -> dict:
    """{group: {label: {attack: {metric: mean, CI, seed SD, diff vs Benign with CI}}}} over each row's
    seeds, intervals by a bootstrap over scenes."""
    groups: dict[str, dict[str, list[dict]]] = {}
    for job in jobs:
        group = job.get("group") or f"{job['model']}/{job['data']}"
        groups.setdefault(group, {}).setdefault(job["label"], []).append(job)
    out: dict = {}
    for group, rows in groups.items():
        benign = next((label for label, js in rows.items() if js[0]["regime"] == "benign"), None)
        out[group] = {}
        for label, members in rows.items():
            reference = rows[benign] if benign is not None and label != benign else None
            cells: dict = {}
            for attack in members[0]["results"]:
                cells[attack] = {}
                for key in members[0]["results"][attack]:
                    values = [
                        m["results"][attack][key] for m in members if key in m["results"].get(attack, {})
                    ]
                    entry = {**seed_spread(values), "values": values}
                    if reference is not None:
                        ref = [m["results"].get(attack, {}).get(key) for m in reference]
                        ref = [v for v in ref if v is not None]
                        if ref:
                            entry["diff"] = entry["mean"] - float(np.mean(ref))
                    # with records: the same mean (the records' agent-weighted means are the metrics),
                    # now with its scene CI, and the difference paired over scenes
                    entry |= scene_intervals(members, reference, attack, key, replicates)
                    cells[attack][key] = entry
            out[group][label] = {"cells": cells, "seeds": sorted(m.get("seed", 0) for m in members)}
        out[group]["_benign"] = benign
    return out


def cell(metric: str, entry: dict | None) -> str:
    """'mean [lo, hi] (diff [lo, hi]*)' in metres or percent; * where the paired CI of the difference to
    Benign excludes 0. Without records: the mean over seeds and the difference of the means only."""
    if entry is None:
        return "-"
    scale, unit = (100.0, " %") if metric in PERCENT else (1.0, "")
    digits = 1 if unit else 2

    def num(x: float, sign: str = "") -> str:
        return f"{scale * x:{sign}.{digits}f}"

    text = num(entry["mean"]) + unit
    if "lo" in entry:
        text += f" [{num(entry['lo'])}, {num(entry['hi'])}]"
    if "diff" in entry:
        text += f" ({num(entry['diff'], '+')}{unit}"
        if "diff_lo" in entry:
            star = "*" if entry["diff_lo"] > 0 or entry["diff_hi"] < 0 else ""
            text += f" [{num(entry['diff_lo'], '+')}, {num(entry['diff_hi'], '+')}]{star}"
        text += ")"
    return text


def table(
    jobs: list[dict], replicates: int = bootstrap.DEFAULT_REPLICATES, summary: dict | None = None
) -> str:
    """Markdown: one block per model + data config group, rows label x attack over the label's seeds
    (mean [95 % scene-bootstrap CI]), brackets: difference to the Benign row, paired over scenes, * where
    its CI excludes 0. `summary`: `aggregate(jobs)` if already computed (the bootstrap is not redone)."""
    summary = summary or aggregate(jobs, replicates)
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
        "--subset-attacks", nargs="*", default=["adaptive"], help="attacks run on the --subset-stride subset"
    )
    parser.add_argument(
        "--subset-stride", type=int, default=8, help="the subset attacks' every k-th record of each scene"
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
                args.subset_stride,
            )
            for job in job_dirs(args.multirun)
        ]
    out = args.out or args.multirun
    out.mkdir(parents=True, exist_ok=True)
    summary = aggregate(jobs)
    text = (
        f"# Table C: adversarial training (test split, attacks {', '.join(args.attacks)}, "
        f"{args.steps or 'their own'} steps; attacked scenes; mean over seeds [95 % CI, bootstrap over "
        "scenes]; brackets: difference to the Benign model, paired over scenes, * where its CI excludes 0)"
        "\n\n" + table(jobs, summary=summary)
    )
    (out / "table_c.md").write_text(text)
    written = {
        "jobs": [{k: v for k, v in job.items() if k != "records"} for job in jobs],
        "aggregate": summary,
    }
    (out / "table_c.json").write_text(json.dumps(written, indent=2, sort_keys=True, default=str))
    print(text)
    print(f"written: {out / 'table_c.md'}, {out / 'table_c.json'}")


if __name__ == "__main__":
    main()
