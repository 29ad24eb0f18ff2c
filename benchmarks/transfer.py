"""Transferability of adversarial histories across models (AdvDO appendix "Transferability Analysis").

python -m benchmarks.transfer [eval.py overrides: data=nuscenes data.test_split=val eval.max_batches=N ...] \\
    --ckpts A.ckpt B.ckpt [...] [--attack opt_init] [--out DIR] [--sources A.ckpt ...]
python -m benchmarks.transfer --merge DIR1/transfer.json DIR2/transfer.json --out DIR

`--sources` computes only those rows (one process per source on several cores); `--merge` joins them.

Adversarial histories are crafted on each source model (white-box, the attack as `eval.py` configures
it) and scored on every target model, on the same batches, scenes and adversarial agents (the adversary
is chosen from the clean scene, so it does not depend on the model). A source's adversarial batches are
computed once and cached (adversarial histories and headings only), then scored on each target with
`trainers.robustness.evaluate_attacks`, exactly as `eval.py` scores a row, so cell (i, i) is the
white-box `eval.py` result of the same attack (tested).

Per metric m (minADE_K, minFDE_K, MR_K, ORR_K):
- `increase[m][i][j]` = m of target j on source i's adversarial histories / m of target j on the clean
  histories - 1 (the relative error increase; the diagonal is `eval.py`'s `<m>_change`);
- `transfer_rate[m][i][j]` = increase[m][i][j] / increase[m][i][i]: the success degree on the target over
  that of the white-box attack on the source (the appendix's definition; the diagonal is 1);
- `transfer_rate_ci[m][i][j]` / `increase_ci[m][i][j]`: 95 % bootstrap CIs over nuScenes scenes
  (`trainers.bootstrap`; the four means of a rate, attacked and clean on target and source, share the
  replicate weights, so it is a paired interval).
- `weak_sources[m]`: sources whose white-box increase is below MIN_WHITE_BOX_INCREASE (5 %; the lower
  end of its CI where known): their rates divide by almost nothing, so transfer.md marks them † and the
  heatmaps print n/m instead of a rate (the increases stay).
The violation rate uses `eval.bounds`, as `eval.py` does.
Writes transfer.json (every cell's full metrics too), transfer.md and one heatmap per metric
(transfer_<metric>.png: rows source, columns target, cells the transfer rate, the increase in brackets).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict
from torch import nn

from advdo.bounds import PhysicalBounds
from advdo.scenes import AttackResult
from data.batch import SceneBatch
from eval import CONF, attack_configs, build_predictor, dataset_bounds, scored_loader
from models.checkpoint import exit_on_checkpoint_error, load_checkpoint
from trainers.bootstrap import bootstrap
from trainers.robustness import evaluate_attacks

log = logging.getLogger(__name__)
METRICS = ("minADE", "minFDE", "MR", "ORR")


class CachedTransfer:
    """An attack that ignores the predictor it is given: it attacks `source` (once per batch, then from
    the cache) and returns the adversarial batch, to be scored on whatever model evaluates it."""

    def __init__(self, source: nn.Module, attack) -> None:
        self.source, self.attack = source, attack
        self.num_frames = getattr(attack, "num_frames", 1)
        self.cache: dict[tuple, AttackResult] = {}
        self.seconds = 0.0

    @staticmethod
    def key(batch: SceneBatch) -> tuple:
        return tuple(batch.scene_name or ()), tuple(batch.frame.tolist()), batch.batch_size

    def __call__(self, predictor: nn.Module, batch: SceneBatch) -> AttackResult:
        key = self.key(batch)
        if key not in self.cache:
            start = time.perf_counter()
            result = self.attack(self.source, batch)
            self.seconds += time.perf_counter() - start
            # keep only what the attack changed, the histories and headings (not the batch and its maps)
            self.cache[key] = (
                dataclasses.replace(result, batch=None),
                result.batch.hist,
                result.batch.heading,
            )
        result, hist, heading = self.cache[key]
        rows = batch.index(result.scene_index) if len(result.scene_index) != batch.batch_size else batch
        return dataclasses.replace(result, batch=rows.replace(hist=hist, heading=heading))


def transfer(cfg: DictConfig, ckpts: list[str], attack_name: str, sources: list[str] | None = None) -> dict:
    """The transfer matrix of `attack_name` over the checkpoints (module docstring); `sources` (a subset
    of the checkpoints, default all) limits the rows, for splitting the work over processes (`merge`)."""
    if len(set(ckpts)) != len(ckpts):
        raise ValueError(f"--ckpts: duplicate checkpoints in {ckpts}")
    for ckpt in ckpts:  # a bad file fails now, not after the dataset bounds (each is loaded again below)
        load_checkpoint(ckpt, key="--ckpts")
    with open_dict(cfg):
        cfg.attacks = [attack_name]
        cfg.attack = None
    (node,) = attack_configs(cfg).values()
    if node.get("bounds") == "stats" and OmegaConf.is_missing(node, "stats"):
        node.stats = str(dataset_bounds(cfg))
    names = unique_names(ckpts)
    rows = names if sources is None else [names[ckpts.index(s)] for s in sources if s in ckpts]
    if sources is not None and len(rows) != len(sources):
        raise ValueError(f"--sources {sources} must be among --ckpts {ckpts}")
    models = {}
    for name, ckpt in zip(names, ckpts, strict=True):
        with open_dict(cfg):
            cfg.ckpt_path = ckpt
        models[name] = build_predictor(cfg, key="--ckpts")
    k, seed = cfg.data.num_samples, cfg.get("seed") or 0
    cells: dict[str, dict[str, dict]] = {}
    records: dict[str, dict[str, dict]] = {}
    seconds: dict[str, float] = {}
    for source in rows:
        attack = CachedTransfer(models[source], instantiate(node))
        cells[source], records[source] = {}, {}
        for target in [source, *[n for n in names if n != source]]:  # white-box first: it fills the cache
            log.info("transfer %s -> %s", source, target)
            rows_of: dict[str, dict] = {}
            out = evaluate_attacks(
                models[target],
                scored_loader(cfg),
                {attack_name: attack},
                k,
                max_batches=cfg.eval.max_batches,
                progress=cfg.eval.progress,
                progress_interval_s=cfg.eval.progress_interval_s,
                seed=seed,
                bounds=PhysicalBounds(**cfg.eval.bounds),  # as eval.py: the same violation rate
                realism=cfg.eval.realism,
                records=rows_of,
            )
            cells[source][target] = out[attack_name]
            records[source][target] = rows_of.get(attack_name, {})
        seconds[source] = attack.seconds
        attack.cache.clear()
    return summarise(attack_name, dict(zip(names, ckpts, strict=True)), cells, seconds, k, records)


def rate_intervals(records: dict, key: str, seed: int = 0) -> tuple[dict, dict]:
    """Bootstrap CIs over scenes of increase[i][j] and transfer_rate[i][j] for metric `key` (per-scene
    records of every cell, `evaluate_attacks(records=...)`), paired: one set of replicate weights for
    the attacked and clean means of target and source."""
    inc_ci: dict[str, dict] = {}
    rate_ci: dict[str, dict] = {}
    for s, row in records.items():
        inc_ci[s], rate_ci[s] = {}, {}
        white = row.get(s)
        for t, rec in row.items():
            if not rec or not white or key not in rec or rec.get("scene") != white.get("scene"):
                continue

            def part(r: dict, field: str) -> dict:
                return {"scene": r["scene"], "agents": r["agents"], "x": r[field]}

            parts = [
                part(rec, key),
                part(rec, f"benign/{key}"),
                part(white, key),
                part(white, f"benign/{key}"),
            ]

            def increase(a, c, *_):
                return a / np.where(c > 0, c, np.nan) - 1

            def rate(a, c, aw, cw):
                white_inc = aw / np.where(cw > 0, cw, np.nan) - 1
                return (a / np.where(c > 0, c, np.nan) - 1) / np.where(
                    np.abs(white_inc) > 1e-12, white_inc, np.nan
                )

            keep = ("value", "lo", "hi", "scenes")
            inc_ci[s][t] = {k: v for k, v in bootstrap(parts, increase, "x", seed=seed).items() if k in keep}
            rate_ci[s][t] = {k: v for k, v in bootstrap(parts, rate, "x", seed=seed).items() if k in keep}
    return inc_ci, rate_ci


# a transfer rate divides by the source's white-box increase: below this (the lower end of its CI where
# there is one) the ratio means nothing, and the source's row is marked
MIN_WHITE_BOX_INCREASE = 0.05


def weak_sources(increase: dict, increase_ci: dict, threshold: float = MIN_WHITE_BOX_INCREASE) -> list[str]:
    """Sources whose own (white-box) increase is below `threshold`, judged on its CI's lower end when the
    CI is known: their transfer rates are ratios to a near-zero number."""
    weak = []
    for s, row in increase.items():
        ci = increase_ci.get(s, {}).get(s)
        if (ci["lo"] if ci else row[s]) < threshold or row[s] != row[s]:
            weak.append(s)
    return weak


def summarise(
    attack: str, models: dict, cells: dict, seconds: dict, k: int, records: dict | None = None
) -> dict:
    """increase / transfer_rate matrices (rows: the sources in `cells`) from the cells' metrics, with
    their bootstrap CIs where the cells' per-scene `records` are given, and per metric the sources whose
    rates mean nothing (`weak_sources`)."""
    increase, rate, increase_ci, rate_ci, weak = {}, {}, {}, {}, {}
    for metric in METRICS:
        key = f"{metric}_{k}"
        if not all(key in c for row in cells.values() for c in row.values()):
            continue  # e.g. ORR without maps
        inc = {
            s: {t: _ratio(c[key], c[f"benign/{key}"]) - 1 for t, c in row.items()} for s, row in cells.items()
        }
        increase[key] = inc
        rate[key] = {s: {t: _ratio(inc[s][t], inc[s][s]) for t in row} for s, row in inc.items()}
        if records:
            increase_ci[key], rate_ci[key] = rate_intervals(records, key)
        weak[key] = weak_sources(inc, increase_ci.get(key, {}))
    return {
        "attack": attack,
        "models": models,
        "num_samples": k,
        "increase": increase,
        "transfer_rate": rate,
        "increase_ci": increase_ci,
        "transfer_rate_ci": rate_ci,
        "weak_sources": weak,
        "attack_seconds": seconds,
        "cells": cells,
        "records": records or {},
    }


def merge(parts: list[dict]) -> dict:
    """One result from results of the same attack and models over disjoint sources (`--sources`)."""
    first = parts[0]
    if any(p["attack"] != first["attack"] or p["models"] != first["models"] for p in parts):
        raise ValueError("transfer results to merge must have the same attack and --ckpts")
    cells = {s: row for p in parts for s, row in p["cells"].items()}
    records = {s: row for p in parts for s, row in p.get("records", {}).items()}
    seconds = {s: v for p in parts for s, v in p["attack_seconds"].items()}
    ordered = {s: cells[s] for s in first["models"] if s in cells}
    return summarise(first["attack"], first["models"], ordered, seconds, first["num_samples"], records)


def unique_names(paths: list[str]) -> list[str]:
    """The shortest path suffixes (without .ckpt) that tell the checkpoints apart: `agentformer_..._map`,
    or `run_a/checkpoints/last` for runs' last.ckpt."""
    parts = [Path(p).with_suffix("").parts for p in paths]
    for depth in range(1, max(len(p) for p in parts) + 1):
        names = ["/".join(p[-depth:]) for p in parts]
        if len(set(names)) == len(names):
            return names
    raise ValueError(f"--ckpts: duplicate checkpoints in {paths}")


def _ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


def markdown(result: dict) -> str:
    names = list(result["models"])
    sources = list(result["cells"])
    lines = [
        f"# Transfer of {result['attack']} (rows: source, columns: target)",
        "",
        "Cells: transfer rate (increase on the target / white-box increase on the source) [95 % bootstrap "
        "CI over scenes, paired]; in brackets the relative error increase on the target. † marks a "
        f"source whose white-box increase is below {100 * MIN_WHITE_BOX_INCREASE:.0f} % (the lower end of "
        "its CI): its rates divide by almost nothing and mean nothing; read its increases instead.",
    ]
    for key, rates in result["transfer_rate"].items():
        weak = set(result.get("weak_sources", {}).get(key, []))
        lines += ["", f"## {key}", "", "| source \\ target | " + " | ".join(names) + " |"]
        lines.append("|---|" + "---:|" * len(names))
        for s in sources:
            cis = result.get("transfer_rate_ci", {}).get(key, {}).get(s, {})
            row = [
                f"{rates[s][t]:.2f}{'†' if s in weak else ''}"
                + (f" [{cis[t]['lo']:.2f}, {cis[t]['hi']:.2f}]" if t in cis else "")
                + f" ({100 * result['increase'][key][s][t]:+.1f} %)"
                for t in names
            ]
            lines.append(f"| {s}{' †' if s in weak else ''} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


TEXT = {"ha": "center", "va": "center", "color": "w", "fontsize": 7}


def cell_label(rate: float, ci: dict | None, increase_percent: float, weak: bool) -> str:
    """A heatmap cell: the transfer rate and its CI (n/m for a weak source), the increase below."""
    if weak:
        return f"n/m\n({increase_percent:+.0f} %)"
    interval = f"\n[{ci['lo']:.2f}, {ci['hi']:.2f}]" if ci else ""
    return f"{rate:.2f}{interval}\n({increase_percent:+.0f} %)"


def heatmaps(result: dict, out: Path) -> list[Path]:
    names, sources = list(result["models"]), list(result["cells"])
    paths = []
    for key, rates in result["transfer_rate"].items():
        values = torch.tensor([[rates[s][t] for t in names] for s in sources])
        fig, ax = plt.subplots(figsize=(2.4 + 1.5 * len(names), 1.8 + 1.2 * len(names)))
        image = ax.imshow(
            values.numpy(), cmap="viridis", vmin=0.0, vmax=max(1.0, float(values.nan_to_num().max()))
        )
        weak = set(result.get("weak_sources", {}).get(key, []))
        for i, s in enumerate(sources):
            cis = result.get("transfer_rate_ci", {}).get(key, {}).get(s, {})
            for j, t in enumerate(names):
                inc = 100 * result["increase"][key][s][t]
                ax.text(j, i, cell_label(rates[s][t], cis.get(t) if s != t else None, inc, s in weak), **TEXT)
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(sources)), [f"{s} †" if s in weak else s for s in sources], fontsize=8)
        ax.set_xlabel("target")
        ax.set_ylabel("source")
        ax.set_title(f"{result['attack']}: transfer rate, {key}", fontsize=9)
        fig.colorbar(image, ax=ax, fraction=0.046)
        fig.tight_layout()
        path = out / f"transfer_{key}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--ckpts", nargs="+", default=[], help="checkpoints (TrajectoryModule or pretrained/)"
    )
    parser.add_argument("--attack", default="opt_init", help="an eval.py attack name (default opt_init)")
    parser.add_argument("--sources", nargs="*", default=None, help="only these of --ckpts as sources")
    parser.add_argument("--merge", nargs="*", default=None, help="merge these transfer.json files instead")
    parser.add_argument("--out", type=Path, default=Path("outputs/transfer"))
    parser.add_argument("overrides", nargs="*", help="eval.py config overrides, e.g. data=nuscenes")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)
    if args.merge:
        parts = [json.loads(Path(p).read_text()) for p in args.merge]
        result = merge(parts)
        result["seconds"] = sum(p.get("seconds", 0.0) for p in parts)
    else:
        if not args.ckpts:
            parser.error("--ckpts is required (or --merge)")
        with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
            cfg = compose(config_name="eval", overrides=args.overrides)
        start = time.perf_counter()
        with exit_on_checkpoint_error():  # one line naming the file, no traceback
            result = transfer(cfg, args.ckpts, args.attack, args.sources)
        result["seconds"] = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "transfer.json").write_text(json.dumps(result, indent=2))
    text = markdown(result)
    (args.out / "transfer.md").write_text(text)
    figures = heatmaps(result, args.out)
    print(text)
    print(f"written: {args.out / 'transfer.json'}, transfer.md, {', '.join(p.name for p in figures)}")


if __name__ == "__main__":
    main()
