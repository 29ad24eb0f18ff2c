"""Plot an Optuna sweep: the objective and its parts against one swept parameter, from the trials' job dirs.

    python -m benchmarks.sweep_plot <sweep dir> --param regime.clean_weight [--out docs/figures/x.png]

Reads every trial's `.hydra/overrides.yaml` and `metrics.json` (so it also works on a sweep that was
stopped before `sweep_summary.json` was written) and plots, per trial, the objective
(`--metric`, default `val/selection_minADE_5`), the clean `val/minADE_5` (the whole val split), the clean
`val_adv/clean/minADE_5` of the attacked batches (the robust criterion's clean term, where the trials
logged it) and the worst attacked `val_adv/<attack>/minADE_5`, in trial order numbered, the best trial
ringed. Prints the trials as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchmarks.report import emit_json
from trainers.regimes import ATTACKED_CLEAN as CLEAN_NAME

# the clean metrics of the attacked validation batches (trainers.module), not an attack
ATTACKED_CLEAN = f"val_adv/{CLEAN_NAME}/minADE_5"


def trials(sweep: Path, param: str, metric: str) -> list[dict]:
    """One row per finished trial: job, the parameter's value, the objective, clean and worst attacked."""
    from omegaconf import OmegaConf

    rows = []
    for job in sorted((p for p in sweep.iterdir() if p.is_dir()), key=lambda p: (len(p.name), p.name)):
        overrides, metrics = job / ".hydra" / "overrides.yaml", job / "metrics.json"
        if not (overrides.is_file() and metrics.is_file()):
            continue
        values = dict(str(o).split("=", 1) for o in OmegaConf.load(overrides) if "=" in str(o))
        if param not in values:
            raise SystemExit(f"--param {param}: trial {job.name} does not sweep it ({sorted(values)})")
        m = json.loads(metrics.read_text())
        attacked = [
            v
            for k, v in m.items()
            if k.startswith("val_adv/") and k.endswith("/minADE_5") and k != ATTACKED_CLEAN
        ]
        rows.append(
            {
                "job": job.name,
                param: float(values[param]),
                metric: m.get(metric),
                "val/minADE_5": m.get("val/minADE_5"),
                ATTACKED_CLEAN: m.get(ATTACKED_CLEAN),
                "worst_attacked_minADE_5": max(attacked) if attacked else None,
            }
        )
    return rows


def plot(rows: list[dict], param: str, metric: str, out: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = [r[param] for r in rows]
    for key, style in (
        (metric, "o"),
        ("val/minADE_5", "s"),
        (ATTACKED_CLEAN, "x"),
        ("worst_attacked_minADE_5", "^"),
    ):
        if all(r[key] is None for r in rows):
            continue
        ax.plot(x, [r[key] for r in rows], style, label=key, alpha=0.8)
    for i, r in enumerate(rows):
        ax.annotate(str(i), (r[param], r[metric]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    best = min(rows, key=lambda r: r[metric])
    ax.plot([best[param]], [best[metric]], "o", ms=14, mfc="none", mec="k", label=f"best: {best[param]:.3f}")
    ax.set_xlabel(param)
    ax.set_ylabel("minADE_5 (m)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("sweep", type=Path, help="the sweep dir (hydra.sweep.dir)")
    parser.add_argument("--param", required=True, help="the swept key, e.g. regime.clean_weight")
    parser.add_argument("--metric", default="val/selection_minADE_5", help="the objective")
    parser.add_argument("--out", type=Path, default=None, help="PNG (default: <sweep>/study.png)")
    args = parser.parse_args()
    rows = trials(args.sweep, args.param, args.metric)
    if not rows:
        raise SystemExit(
            f"{args.sweep}: no finished trial (job dirs with .hydra/overrides.yaml and metrics.json)"
        )
    out = plot(
        rows,
        args.param,
        args.metric,
        args.out or args.sweep / "study.png",
        f"{args.sweep.name}: {len(rows)} trials",
    )
    emit_json({"sweep": str(args.sweep), "plot": str(out), "trials": rows}, None)


if __name__ == "__main__":
    main()
