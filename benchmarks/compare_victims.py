"""Does a model feature change robustness? Two victims' Table 1 runs on the same scenes, compared attack by
attack: the paper's question (4), e.g. AgentFormer with against without the map. Markdown + JSON.

    python -m benchmarks.compare_victims \\
        --a agentformer_small_dlow_nuscenes_map  <table1 run dirs of A> \\
        --b agentformer_small_dlow_nuscenes_nomap <table1 run dirs of B>

The run dirs are those `benchmarks.table1` reads (`eval.py ... eval.records=true`, see its docstring);
both victims must have scored the same scenes. Per attack, for minADE_5 and minFDE_5:
- each victim's relative increase over its own benign prediction of the attacked scenes, A / C - 1;
- the difference of the two increases (A's minus B's, in percentage points) and of the absolute
  increases (A - C, in m), each with a 95 % CI from one bootstrap over **scenes** shared by all four
  means (both victims' attacked and benign errors), so scene difficulty cancels;
- `significant`: the CI of the difference of relative increases excludes 0.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks.table1 import ATTACKS, load_runs
from trainers import bootstrap
from trainers.bootstrap import percent_ci

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "compare_victims"
METRICS = ("minADE_5", "minFDE_5")


def difference_of_increases(a_attacked, a_clean, b_attacked, b_clean) -> np.ndarray:
    """(A_a / C_a - 1) - (A_b / C_b - 1): how much more victim a's error rises under the attack."""
    return bootstrap.relative_change(a_attacked, a_clean) - bootstrap.relative_change(b_attacked, b_clean)


def difference_of_gains(a_attacked, a_clean, b_attacked, b_clean) -> np.ndarray:
    """(A_a - C_a) - (A_b - C_b), in the metric's unit."""
    return (a_attacked - a_clean) - (b_attacked - b_clean)


def compare(
    a_dirs: Sequence[Path], b_dirs: Sequence[Path], replicates: int = bootstrap.DEFAULT_REPLICATES
) -> dict[str, dict]:
    """{attack: {metric: {increase_a, increase_b, difference, gain_difference, significant}}} over the
    attacks both victims ran (the unattacked row aside)."""
    _, records_a = load_runs(a_dirs)
    _, records_b = load_runs(b_dirs)
    shared = [a for a in ATTACKS if a in records_a and a in records_b and a != "none"]
    shared += sorted((set(records_a) & set(records_b)) - set(ATTACKS) - {"none"})
    if not shared:
        raise SystemExit(
            f"no attack run by both victims: {sorted(records_a)} vs {sorted(records_b)} "
            "(the 'none' row aside)"
        )
    rows: dict[str, dict] = {}
    for attack in shared:
        ra, rb = records_a[attack], records_b[attack]
        rows[attack] = {}
        for metric in METRICS:
            parts = [ra, bootstrap.benign_view(ra, metric), rb, bootstrap.benign_view(rb, metric)]
            try:
                inc_a = bootstrap.bootstrap(
                    parts[:2], bootstrap.relative_change, metric, replicates=replicates
                )
                inc_b = bootstrap.bootstrap(
                    parts[2:], bootstrap.relative_change, metric, replicates=replicates
                )
                diff = bootstrap.bootstrap(parts, difference_of_increases, metric, replicates=replicates)
                gain = bootstrap.bootstrap(parts, difference_of_gains, metric, replicates=replicates)
            except ValueError as err:
                raise SystemExit(
                    f"attack {attack!r}: {err} (the two victims must score the same val records)"
                ) from err
            rows[attack][metric] = {
                "increase_a": inc_a,
                "increase_b": inc_b,
                "difference": diff,
                "gain_difference": gain,
                "significant": not diff["lo"] <= 0.0 <= diff["hi"],
            }
    return rows


def markdown(name_a: str, name_b: str, rows: dict[str, dict]) -> str:
    lines = [
        f"# {name_a} (a) against {name_b} (b): increase under attack, paired over the same scenes",
        "",
        "Relative increase over each victim's own benign prediction of the attacked scenes, A / C - 1, with "
        "95 % CIs by a bootstrap over scenes (the same draws for all four means); difference = a's increase "
        "minus b's (percentage points); gain difference = (A - C)_a - (A - C)_b in m. "
        "`python -m benchmarks.compare_victims --a ... --b ...` rebuilds it.",
        "",
        "| attack | metric | increase, a | increase, b | difference (points) | gain difference (m) "
        "| significant |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for attack, metrics in rows.items():
        for metric, e in metrics.items():
            g = e["gain_difference"]
            lines.append(
                f"| {attack} | {metric} | {percent_ci(e['increase_a'])} | {percent_ci(e['increase_b'])} | "
                f"{percent_ci(e['difference'])} | {g['value']:+.3f} [{g['lo']:+.3f}, {g['hi']:+.3f}] | "
                f"{'yes' if e['significant'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--a", nargs="+", required=True, metavar=("NAME", "DIR"), help="victim a, its run dirs"
    )
    parser.add_argument(
        "--b", nargs="+", required=True, metavar=("NAME", "DIR"), help="victim b, its run dirs"
    )
    parser.add_argument("--out", type=Path, default=None, help=f"default {DEFAULT_OUT}/<a>_vs_<b>")
    parser.add_argument("--replicates", type=int, default=bootstrap.DEFAULT_REPLICATES)
    args = parser.parse_args(argv)
    for flag, values in (("--a", args.a), ("--b", args.b)):
        if len(values) < 2:
            parser.error(f"{flag} takes a victim name and at least one run dir, got {values}")
    (name_a, *dirs_a), (name_b, *dirs_b) = args.a, args.b
    rows = compare([Path(d) for d in dirs_a], [Path(d) for d in dirs_b], args.replicates)
    folder = args.out or DEFAULT_OUT / f"{name_a}_vs_{name_b}"
    folder.mkdir(parents=True, exist_ok=True)
    out = {"a": {"victim": name_a, "runs": dirs_a}, "b": {"victim": name_b, "runs": dirs_b}, "rows": rows}
    (folder / "compare.json").write_text(json.dumps(out, indent=2))
    text = markdown(name_a, name_b, rows)
    (folder / "compare.md").write_text(text)
    print(text)
    print(f"wrote {folder / 'compare.md'} and compare.json")


if __name__ == "__main__":
    np.seterr(invalid="ignore")
    main()
