"""The paper's attack tables for one victim, from `eval.py` runs with per-scene records: Table 1 with
95 % intervals by a bootstrap over scenes, the planning-aware table and Motion / Interaction; Markdown +
JSON, the paper's numbers beside.

    R=pretrained/agentformer_small_dlow_nuscenes_map.ckpt
    E="data=nuscenes data.test_split=val eval.records=true eval.figures=0 logger=none"
    python eval.py ckpt_path=$R $E 'attacks=[none,search,search_star]' hydra.run.dir=<out>/a
    python eval.py ckpt_path=$R $E 'attacks=[opt_init,opt_end]' hydra.run.dir=<out>/b
    python -m benchmarks.table1 --victim agentformer_small_dlow_nuscenes_map <out>/a <out>/b
    python -m benchmarks.table1 --combine benchmarks/results/table1/*/table1.json   # all victims, one table

Every run dir holds `robustness.json` (the metrics per attack) and `records.json` (per attacked scene
row: its scene and the sums of the per-agent metrics over its scored agents, `eval.records=true`). The
runs of one victim must score the same scenes (the same data config), which the paired intervals check.

- minADE_5 / minFDE_5 / MR_5 / ORR_5 over the attacked scenes' scored agents, each with its 95 % CI by a
  bootstrap over scenes (`trainers.bootstrap`: val's 185 scenes hold about 24 consecutive frames each,
  so records are not independent);
- the change of minADE_5 over the benign prediction of the same scenes (`minADE_5_change`), with a
  paired CI (both from the same scene draws);
- VR (curvature-bound violation rate of the adversarial histories), PI-* with the ground-truth
  sensitivity weights shared by every row, the effective number of agents those weights rest on,
  ΔSensitivity, and minADE_5 of the adversarial agent (Motion) and of the other scored agents
  (Interaction), as `eval.py` reports them (point values: the records carry no per-scene sums of these).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from trainers import bootstrap

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "table1"
ATTACKS = ("none", "search", "search_star", "opt_end", "opt_init")
METRICS = ("minADE_5", "minFDE_5", "MR_5", "ORR_5")
PLANNING = ("PI-ADE_5", "PI-FDE_5", "PI-MR_5", "PI-ORR_5")
GROUPS = ("motion/minADE_5", "interaction/minADE_5")
# eval.py's values taken as they are (no per-scene sums in the records)
POINT_VALUES = (
    "VR",
    "attacked",
    "PI_effective_agents_5",
    "delta_sensitivity",
    "delta_sensitivity_abs",
    *PLANNING,
    *GROUPS,
    *(f"benign/{k}" for k in (*PLANNING, *GROUPS)),
)
# The paper's Table 1 (ADE, FDE, MR, ORR, VR) per victim; its "search+" is our `search` (Zhang et al.'s
# dataset-statistics bounds), its "search" our `search_star` (physical bounds, curvature bounded).
PAPER = {
    "agentformer_map": {
        "none": (1.83, 3.81, 0.282, 0.047, 0.0),
        "search": (2.34, 4.78, 0.343, 0.066, 0.10),
        "search_star": (1.88, 3.89, 0.292, 0.048, 0.0),
        "opt_end": (2.23, 4.54, 0.345, 0.063, 0.0),
        "opt_init": (3.39, 5.75, 0.440, 0.104, 0.0),
    },
    "agentformer_nomap": {
        "none": (2.20, 4.82, 0.350, 0.073, 0.0),
        "search": (2.66, 5.53, 0.403, 0.089, 0.09),
        "search_star": (2.20, 4.94, 0.351, 0.074, 0.0),
        "opt_end": (2.54, 5.54, 0.393, 0.088, 0.0),
        "opt_init": (3.81, 6.01, 0.498, 0.133, 0.0),
    },
    "trajectron_map": {
        "none": (1.88, 4.10, 0.351, 0.079, 0.0),
        "search": (2.53, 5.03, 0.444, 0.094, 0.12),
        "search_star": (1.93, 4.26, 0.363, 0.083, 0.0),
        "opt_end": (2.48, 5.57, 0.475, 0.113, 0.0),
        "opt_init": (3.20, 8.56, 0.572, 0.159, 0.0),
    },
    "trajectron_nomap": {
        "none": (2.10, 5.00, 0.411, 0.096, 0.0),
        "search": (2.76, 8.02, 0.505, 0.161, 0.14),
        "search_star": (2.17, 5.25, 0.422, 0.100, 0.0),
        "opt_end": (2.49, 7.54, 0.495, 0.142, 0.0),
        "opt_init": (3.58, 9.36, 0.768, 0.178, 0.0),
    },
}
# The paper's planning-aware table (`tab:attack_results_plan`: PI-ADE, PI-FDE, PI-MR, PI-ORR) per victim
PAPER_PLANNING = {
    "agentformer_map": {
        "none": (1.38, 2.76, 0.205, 0.228),
        "search": (1.62, 3.32, 0.257, 0.252),
        "search_star": (1.39, 2.79, 0.214, 0.230),
        "opt_end": (1.57, 3.11, 0.237, 0.248),
        "opt_init": (2.05, 3.81, 0.329, 0.290),
    },
    "agentformer_nomap": {
        "none": (1.46, 3.76, 0.268, 0.303),
        "search": (1.63, 4.12, 0.289, 0.342),
        "search_star": (1.49, 3.74, 0.275, 0.311),
        "opt_end": (1.63, 4.11, 0.282, 0.393),
        "opt_init": (2.24, 5.91, 0.343, 0.413),
    },
    "trajectron_map": {
        "none": (1.42, 2.81, 0.265, 0.256),
        "search": (1.68, 3.38, 0.292, 0.283),
        "search_star": (1.43, 2.83, 0.267, 0.277),
        "opt_end": (1.65, 3.14, 0.272, 0.281),
        "opt_init": (2.11, 3.85, 0.378, 0.327),
    },
    "trajectron_nomap": {
        "none": (1.76, 3.20, 0.309, 0.440),
        "search": (2.02, 3.96, 0.350, 0.496),
        "search_star": (1.77, 3.25, 0.310, 0.468),
        "opt_end": (1.95, 3.55, 0.316, 0.463),
        "opt_init": (2.46, 4.26, 0.412, 0.537),
    },
}
# The paper's Motion / Interaction table (`tab:motion_interaction_ablation`, minADE of the adversarial
# agent / of the other agents; one attack, one row per backbone, the map version not stated)
PAPER_MOTION_INTERACTION = {"agentformer": (8.12, 2.03), "trajectron": (8.75, 1.98)}


def paper_key(victim: str) -> str | None:
    """PAPER's key of a victim name (`agentformer_..._map`, `trajectron_..._nomap`, ...), or None."""
    model = next((m for m in ("agentformer", "trajectron") if victim.startswith(m)), None)
    if model is None:
        return None
    return f"{model}_{'nomap' if victim.endswith('nomap') else 'map'}"


def load_runs(dirs: Sequence[Path]) -> tuple[dict[str, dict], dict[str, dict]]:
    """(metrics, records) per attack from the run dirs; an attack in two dirs or a dir without records
    is an error naming the file."""
    metrics: dict[str, dict] = {}
    records: dict[str, dict] = {}
    for d in dirs:
        for name in ("robustness.json", "records.json"):
            if not (d / name).is_file():
                hint = " (run eval.py with eval.records=true)" if name == "records.json" else ""
                raise SystemExit(f"{d / name}: missing{hint}")
        run_metrics = json.loads((d / "robustness.json").read_text())
        run_records = json.loads((d / "records.json").read_text())
        for attack, values in run_metrics.items():
            if attack in metrics:
                raise SystemExit(f"{d / 'robustness.json'}: attack {attack!r} is also in another run dir")
            if attack not in run_records:
                raise SystemExit(f"{d / 'records.json'}: no records of attack {attack!r}")
            metrics[attack], records[attack] = values, run_records[attack]
    return metrics, records


def table(victim: str, dirs: Sequence[Path], replicates: int = bootstrap.DEFAULT_REPLICATES) -> dict:
    metrics, records = load_runs(dirs)
    rows = {}
    for attack in [a for a in ATTACKS if a in metrics] + sorted(set(metrics) - set(ATTACKS)):
        recs, m = records[attack], metrics[attack]
        row = {metric: bootstrap.mean_ci(recs, metric, replicates=replicates) for metric in METRICS}
        row["minADE_5_change"] = bootstrap.bootstrap(
            [recs, bootstrap.benign_view(recs, "minADE_5")],
            lambda attacked, benign: attacked / benign - 1,
            "minADE_5",
            replicates=replicates,
        )
        row.update({key: m.get(key) for key in POINT_VALUES})
        rows[attack] = row
    key = paper_key(victim)
    return {"victim": victim, "runs": [str(d) for d in dirs], "rows": rows, "paper": PAPER.get(key or "", {})}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _paper_ref(p: Sequence[float] | None) -> str:
    """A paper row: its two errors in metres, the rates (MR, ORR[, VR]) in percent; '-' where none."""
    return " / ".join([f"{x:.2f}" for x in p[:2]] + [_pct(x) for x in p[2:]]) if p else "-"


def _planning_cells(row: dict) -> list[str]:
    return [(_pct if k.startswith(("PI-MR", "PI-ORR")) else _num)(row.get(k)) for k in PLANNING]


def _cell(metric: str, e: dict) -> str:
    fmt = _pct if metric.startswith(("MR", "ORR")) else _num
    return f"{fmt(e['value'])} [{fmt(e['lo'])}, {fmt(e['hi'])}]"


def markdown(out: dict) -> str:
    paper = out["paper"]
    lines = [
        f"# Table 1: {out['victim']}",
        "",
        "Attacked scenes only; 95 % CI by a bootstrap over scenes; the change is paired with the benign "
        "prediction of the same scenes. Paper: its Table 1 (ADE / FDE / MR / ORR / VR; its search+ is our "
        f"search, its search our search_star). Runs: {', '.join(out['runs'])}. Rebuild: `python -m "
        f"benchmarks.table1 --victim {out['victim']} <run dirs>`.",
        "",
        "| attack | " + " | ".join(METRICS) + " | minADE_5 change | VR | scenes | paper |",
        "|---|" + "---|" * len(METRICS) + "---|---:|---:|---|",
    ]
    for attack, row in out["rows"].items():
        ref = _paper_ref(paper.get(attack))
        change = row["minADE_5_change"]
        lines.append(
            f"| {attack} | "
            + " | ".join(_cell(m, row[m]) for m in METRICS)
            + f" | {_pct(change['value'])} [{_pct(change['lo'])}, {_pct(change['hi'])}]"
            + f" | {_pct(row['VR'])} | {row['minADE_5']['scenes']} | {ref} |"
        )
    lines += [
        "",
        "Planning-aware (ground-truth sensitivity weights, the same in every row: `benign/PI-ADE_5` is the "
        "unattacked prediction of the same scenes under the same weights), effective agents (Σw)² / Σw², "
        "ΔSensitivity (signed; magnitude); paper: its planning-aware table (PI-ADE / PI-FDE / PI-MR / "
        "PI-ORR):",
        "",
        "| attack | "
        + " | ".join(PLANNING)
        + " | benign PI-ADE_5 | effective agents | ΔSensitivity | paper |",
        "|---|" + "---:|" * len(PLANNING) + "---:|---:|---:|---|",
    ]
    paper_planning = PAPER_PLANNING.get(paper_key(out["victim"]) or "", {})
    for attack, row in out["rows"].items():
        ref = _paper_ref(paper_planning.get(attack))
        parts = _planning_cells(row)
        eff = row["PI_effective_agents_5"]
        ds, dsa = row["delta_sensitivity"], row["delta_sensitivity_abs"]
        lines.append(
            f"| {attack} | "
            + " | ".join(parts)
            + f" | {_num(row['benign/PI-ADE_5'])} | {'-' if eff is None else f'{eff:.1f}'}"
            + f" | {'-' if ds is None else f'{ds:.3f} ({dsa:.3f})'} | {ref} |"
        )
    lines += [
        "",
        "Motion (the adversarial agent) / Interaction (the other scored agents), minADE_5, attacked "
        "(benign prediction of the same scenes):",
        "",
        "| attack | Motion | Interaction |",
        "|---|---:|---:|",
    ]
    for attack, row in out["rows"].items():
        lines.append(
            f"| {attack} | {_num(row['motion/minADE_5'])} ({_num(row['benign/motion/minADE_5'])}) | "
            f"{_num(row['interaction/minADE_5'])} ({_num(row['benign/interaction/minADE_5'])}) |"
        )
    return "\n".join(lines) + "\n"


def combined_markdown(tables: Sequence[dict]) -> str:
    """Table 1 of several victims (their `table1.json`) in one table, the paper's numbers beside, and per
    victim the paper's two claims checked: Opt-init's minADE_5 increase above search*'s, AdvDO's VR <= 1 %."""
    lines = [
        "# Table 1: every victim",
        "",
        "Per victim its `benchmarks/results/table1/<victim>/table1.md` (every column, the runs, the "
        "planning-aware and Motion / Interaction tables). Attacked scenes only; [95 % CI by a bootstrap over "
        "scenes]; the change is paired with the benign prediction of the same scenes. Paper: ADE / FDE / "
        "MR / ORR / VR of its Table 1 (its search+ is our search, its search our search_star). Rebuild: "
        "`python -m benchmarks.table1 --combine <table1.json ...>`.",
        "",
        "| victim | attack | minADE_5 | minFDE_5 | MR_5 | ORR_5 | minADE_5 change | VR | paper |",
        "|---|---|---|---:|---:|---:|---|---:|---|",
    ]
    checks = []
    for out in tables:
        paper = out["paper"]
        for attack in [a for a in ATTACKS if a in out["rows"]]:
            row, ref = out["rows"][attack], _paper_ref(paper.get(attack))
            change = row["minADE_5_change"]
            lines.append(
                f"| {out['victim']} | {attack} | {_cell('minADE_5', row['minADE_5'])} | "
                f"{_num(row['minFDE_5']['value'])} | {_pct(row['MR_5']['value'])} | "
                f"{_pct(row['ORR_5']['value'])} | {_pct(change['value'])} [{_pct(change['lo'])}, "
                f"{_pct(change['hi'])}] | {_pct(row['VR'])} | {ref} |"
            )
        rows = out["rows"]
        if "opt_init" in rows and "search_star" in rows:
            opt, star = rows["opt_init"]["minADE_5_change"], rows["search_star"]["minADE_5_change"]
            order = "holds" if opt["value"] > star["value"] else "**fails**"
            overlap = " (intervals overlap)" if opt["lo"] <= star["hi"] and star["lo"] <= opt["hi"] else ""
            vr = max(rows[a]["VR"] or 0.0 for a in ("opt_init", "opt_end") if a in rows)
            checks.append(
                f"- {out['victim']}: Opt-init {_pct(opt['value'])} against search* {_pct(star['value'])}: "
                f"the paper's order {order}{overlap}; AdvDO's highest VR {_pct(vr)} "
                f"({'<=' if vr <= 0.01 else '**>**'} 1 %)."
            )
    lines += [
        "",
        "Planning-aware (ground-truth sensitivity weights shared by every row of a victim; point values), "
        "the paper's `tab:attack_results_plan` beside (PI-ADE / PI-FDE / PI-MR / PI-ORR):",
        "",
        "| victim | attack | PI-ADE_5 | PI-FDE_5 | PI-MR_5 | PI-ORR_5 | ΔSensitivity | paper |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for out in tables:
        paper = PAPER_PLANNING.get(paper_key(out["victim"]) or "", {})
        for attack in [a for a in ATTACKS if a in out["rows"]]:
            row, ref = out["rows"][attack], _paper_ref(paper.get(attack))
            parts = _planning_cells(row)
            lines.append(
                f"| {out['victim']} | {attack} | "
                + " | ".join(parts)
                + f" | {_num(row.get('delta_sensitivity'))} | {ref} |"
            )
    lines += [
        "",
        "Motion (minADE_5 of the adversarial agent) / Interaction (of the other scored agents), attacked "
        "(benign prediction of the same scenes); paper: its `tab:motion_interaction_ablation` (one row per "
        "backbone):",
        "",
        "| victim | attack | Motion | Interaction | paper Motion / Interaction |",
        "|---|---|---:|---:|---|",
    ]
    for out in tables:
        model = next((m for m in PAPER_MOTION_INTERACTION if out["victim"].startswith(m)), None)
        for attack in [a for a in ("opt_end", "opt_init") if a in out["rows"]]:
            row = out["rows"][attack]
            paper_mi = PAPER_MOTION_INTERACTION.get(model or "") if attack == "opt_init" else None
            ref = f"{paper_mi[0]:.2f} / {paper_mi[1]:.2f}" if paper_mi else "-"
            lines.append(
                f"| {out['victim']} | {attack} | {_num(row['motion/minADE_5'])} "
                f"({_num(row['benign/motion/minADE_5'])}) | {_num(row['interaction/minADE_5'])} "
                f"({_num(row['benign/interaction/minADE_5'])}) | {ref} |"
            )
    lines += ["", "The paper's claims, per victim:", "", *checks]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--victim", help="name of the evaluated predictor (its release)")
    parser.add_argument("dirs", nargs="*", type=Path, help="eval.py run dirs (eval.records=true)")
    parser.add_argument("--out", type=Path, default=None, help=f"default {DEFAULT_OUT}/<victim>")
    parser.add_argument("--replicates", type=int, default=bootstrap.DEFAULT_REPLICATES)
    parser.add_argument(
        "--combine", nargs="+", type=Path, help=f"victims' table1.json: one table (default out {DEFAULT_OUT})"
    )
    args = parser.parse_args(argv)
    if args.combine:
        if args.victim or args.dirs:
            parser.error("--combine takes table1.json files only (no --victim, no run dirs)")
        for path in args.combine:
            if not path.is_file():
                parser.error(f"--combine: {path}: no such file (write it with --victim <victim> <run dirs>)")
        text = combined_markdown([json.loads(path.read_text()) for path in args.combine])
        folder = args.out or DEFAULT_OUT
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "all_victims.md").write_text(text)
        print(text)
        print(f"wrote {folder / 'all_victims.md'}")
        return
    if not args.victim or not args.dirs:
        parser.error("--victim and at least one run dir are required (or --combine <table1.json ...>)")
    out = table(args.victim, args.dirs, args.replicates)
    folder = args.out or DEFAULT_OUT / args.victim
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "table1.json").write_text(json.dumps(out, indent=2))
    text = markdown(out)
    (folder / "table1.md").write_text(text)
    print(text)
    print(f"wrote {folder / 'table1.md'} and table1.json")


if __name__ == "__main__":
    np.seterr(invalid="ignore")
    main()
