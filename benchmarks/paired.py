"""Two models scored on the same scenes, compared: each one's mean with its 95 % interval and their paired
difference and relative change, by a bootstrap over scenes; JSON on stdout.

    python -m benchmarks.paired <eval run dir A> <eval run dir B> [--attack none] [--metrics minADE_5 ...]
    python -m benchmarks.paired A1 B1 --against A2 B2     # two settings side by side (e.g. eval.score_draws)

A and B are `eval.py` run dirs with `records.json` (`eval.records=true`) that scored the same scenes
under `--attack` (the same data config): A is the model, B the reference. `--against A2 B2` adds a second
pair, e.g. the same two checkpoints scored with another setting, and reports how much narrower (or wider)
the paired interval of the first pair is than that of the second: `width_ratio` = width(A, B) / width(A2, B2).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from trainers import bootstrap

METRICS = ("minADE_5", "minFDE_5", "MR_5", "ORR_5")


def load_records(run: Path, attack: str) -> dict:
    path = Path(run) / "records.json"
    if not path.is_file():
        raise SystemExit(f"{path}: no records (run eval.py with eval.records=true)")
    records = json.loads(path.read_text())
    if attack not in records:
        raise SystemExit(f"{path}: no records of attack {attack!r}; it has {sorted(records)}")
    return records[attack]


def compare(
    model: dict, reference: dict, metrics: Sequence[str], replicates: int = bootstrap.DEFAULT_REPLICATES
) -> dict:
    """Per metric: both means with CIs, the paired difference model - reference and the relative change
    model / reference - 1 (same scene draws for both), and the difference's CI width."""
    out = {}
    for metric in metrics:
        if metric not in model or metric not in reference:
            continue
        kw = {"replicates": replicates}
        diff = bootstrap.paired_difference(model, reference, metric, **kw)
        out[metric] = {
            "model": bootstrap.mean_ci(model, metric, **kw),
            "reference": bootstrap.mean_ci(reference, metric, **kw),
            "difference": diff,
            "relative_change": bootstrap.bootstrap(
                [model, reference], bootstrap.relative_change, metric, **kw
            ),
            "difference_width": diff["hi"] - diff["lo"],
        }
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("model", type=Path)
    parser.add_argument("reference", type=Path)
    parser.add_argument("--against", type=Path, nargs=2, metavar=("MODEL2", "REFERENCE2"))
    parser.add_argument("--attack", default="none")
    parser.add_argument("--metrics", nargs="+", default=list(METRICS))
    parser.add_argument("--replicates", type=int, default=bootstrap.DEFAULT_REPLICATES)
    args = parser.parse_args(argv)
    pair = [load_records(p, args.attack) for p in (args.model, args.reference)]
    out: dict = {
        "attack": args.attack,
        "model": str(args.model),
        "reference": str(args.reference),
        "metrics": compare(*pair, args.metrics, args.replicates),
    }
    if args.against:
        second = [load_records(p, args.attack) for p in args.against]
        out["against"] = {
            "model": str(args.against[0]),
            "reference": str(args.against[1]),
            "metrics": compare(*second, args.metrics, args.replicates),
        }
        out["width_ratio"] = {
            m: out["metrics"][m]["difference_width"] / out["against"]["metrics"][m]["difference_width"]
            for m in out["metrics"]
            if m in out["against"]["metrics"] and out["against"]["metrics"][m]["difference_width"] > 0
        }
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
