"""The robust-training experiment (Table C) as a resumable grid: fine-tune, evaluate, tabulate, job by job.

    python -m benchmarks.robust_grid --victim trajectron_nuscenes_map \
        --jobs benign:0,1,2 rob_ours:0,1,2 rob_search:0,1 [--workers 2] [--hours 2.5]
    python -m benchmarks.robust_grid --victim trajectron_nuscenes_map --table   # the table only

A job is (victim, row, seed): `python train.py victim=<victim> experiment=<row> seed=<seed>` in the job
dir `<root>/<victim>/<row>/seed<seed>/`, then `python eval.py` of its final weights on the strided val
subset (`data.test_stride=4`: every 4th record of each of the 185 val scenes) under `--attacks` at the
paper's 30 steps, with per-scene records. Every row of a victim trains the same optimizer steps from the
same released checkpoint (the victim config), so the final weights are compared; val is never used to
select anything (training validates on train:tune).

Resumable at every level, so a stopped session loses at most the epoch in progress:
- a job whose `result.json` exists is skipped;
- a job with `checkpoints/last.ckpt` but no `weights.ckpt` resumes training from it
  (`ckpt_path=.../last.ckpt`);
- a job with `weights.ckpt` (its final predictor weights, release layout) but no evaluation is evaluated;
- an evaluation that finished but is missing from `result.json` (stopped in between) is entered, not rerun.
`--hours` stops starting new jobs after that much wall time (a piece of the experiment); running jobs
finish. A job that fails (a command's error, an unreadable file) is reported `[failed]` and the others go
on; the grid then exits 1, naming the failed jobs.
After each job the victim's `table.md` / `table.json` are rewritten from every finished job: mean over
seeds, 95 % CI by a bootstrap over scenes (`trainers.bootstrap`, the same scene draws for every job, so
differences are paired), the seeds' spread, and the difference to the Benign row.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from omegaconf import OmegaConf

from advdo.atomic import atomic_path, atomic_write_text
from benchmarks.report import cpu_model
from models.checkpoint import last_checkpoint, load_checkpoint
from trainers import bootstrap
from trainers.bootstrap import percent_ci

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_GRID = ROOT / "benchmarks" / "results" / "robust_grid"
ATTACKS = ("none", "search_star", "opt_init", "opt_end")
# rows of the table, in order (`name@K`: the attack with K PGD steps, e.g. the 5-step check of the pilot)
TABLE_ATTACKS = ("none", "search_star", "opt_init", "opt_end", "adaptive", "opt_init@5")


def in_table_order(attacks) -> list[str]:
    """TABLE_ATTACKS first, in their order, then any other evaluated attack (e.g. adaptive@30) by name."""
    known = [a for a in TABLE_ATTACKS if a in attacks]
    return known + sorted(set(attacks) - set(TABLE_ATTACKS))


TABLE_METRICS = ("minADE_5", "minFDE_5", "MR_5", "ORR_5")
# the paper's numbers (ADE / FDE / MR / ORR), reference-notes section 8: Table C for AgentFormer with map,
# Table 1's benign and Opt-init rows for Trajectron++ with map (the paper has no Table C for it)
PAPER = {
    "agentformer": {
        ("benign", "none"): (1.83, 3.81, 0.282, 0.047),
        ("benign", "opt_init"): (3.39, 5.75, 0.440, 0.104),
        ("rob_search", "none"): (2.69, 5.82, 0.378, 0.102),
        ("rob_search", "opt_init"): (2.81, 5.92, 0.422, 0.138),
        ("rob_ours", "none"): (2.38, 5.03, 0.351, 0.081),
        ("rob_ours", "opt_init"): (2.54, 5.21, 0.364, 0.089),
    },
    "trajectron": {
        ("benign", "none"): (1.88, 4.10, 0.351, 0.079),
        ("benign", "opt_init"): (3.20, 8.56, 0.572, 0.159),
    },
}


def paper_numbers(victim: str) -> dict:
    return next((v for k, v in PAPER.items() if victim.startswith(k)), {})


# the parameter that `<row>+<defence>@<value>` sets, per conf/defence option
DEFENCE_PARAMETER = {
    "randomized_smoothing": "sigma",
    "randomized_smoothing_n4": "sigma",
    "trajectory_smoothing": "detect_threshold",
}
# evaluated on every K-th record of each scene instead of --stride (the adaptive evaluation costs about
# 40 paper-setting attacks: every 8th record, still all 185 val scenes)
ATTACK_STRIDE = {"adaptive": 8}
# The augmentation table: each row trained with AdvDO augmentation, and the row it adds augmentation to
AUGMENTED = {"aug_advdo": "benign", "rob_ours_aug": "rob_ours_tuned"}
# The paper's augmentation table (AgentFormer, clean minADE_5 / minFDE_5): Benign -> + AdvDO augmentation
PAPER_AUGMENTATION = {"agentformer": ((1.83, 3.81), (1.69, 3.57))}


def split_row(row: str) -> tuple[str, str | None, str | None]:
    """`<row>[+<defence>[@<value>]]` -> (trained row, defence or None, value or None)."""
    trained, plus, defence = row.partition("+")
    if not plus:
        return trained, None, None
    name, at, value = defence.partition("@")
    return trained, name, value if at else None


@dataclass(frozen=True)
class Job:
    victim: str
    row: str  # a conf/experiment option (benign, rob_ours, ...), or `<row>+<defence>[@<value>]`
    seed: int

    def dir(self, root: Path) -> Path:
        return root / self.victim / self.row / f"seed{self.seed}"

    @property
    def name(self) -> str:
        return f"{self.victim}/{self.row}/seed{self.seed}"

    @property
    def trained(self) -> Job:
        """The job whose weights this one evaluates: itself, or for a defended row the undefended one
        (a test-time defence trains nothing)."""
        return Job(self.victim, split_row(self.row)[0], self.seed)

    @property
    def defence_overrides(self) -> list[str]:
        """eval.py overrides of the row's test-time defence (none for a plain row)."""
        _, name, value = split_row(self.row)
        if name is None:
            return []
        return [
            f"defence={name}",
            *([f"defence.{DEFENCE_PARAMETER[name]}={value}"] if value is not None else []),
        ]


def parse_jobs(victim: str, specs: Sequence[str]) -> list[Job]:
    """`row:0,1,2` specs -> jobs; an unknown row (no conf/experiment/<row>.yaml) is an error. A row
    `<row>+<defence>[@<value>]` (e.g. `benign+randomized_smoothing@0.1`) evaluates `<row>`'s weights of the
    same seed under the test-time defence conf/defence/<defence>.yaml, `@<value>` setting its
    DEFENCE_PARAMETER (sigma for randomized smoothing)."""
    jobs = []
    for spec in specs:
        row, sep, seeds = spec.partition(":")
        trained, name, value = split_row(row)
        if not (ROOT / "conf" / "experiment" / f"{trained}.yaml").is_file():
            raise SystemExit(f"--jobs {spec!r}: no conf/experiment/{trained}.yaml")
        if name is not None:
            if not (ROOT / "conf" / "defence" / f"{name}.yaml").is_file():
                options = sorted(q.stem for q in (ROOT / "conf" / "defence").glob("*.yaml"))
                raise SystemExit(f"--jobs {spec!r}: no conf/defence/{name}.yaml; options: {options}")
            if value is not None and name not in DEFENCE_PARAMETER:
                raise SystemExit(f"--jobs {spec!r}: defence {name!r} takes no @<value>")
            try:
                float(value) if value is not None else None
            except ValueError:
                raise SystemExit(f"--jobs {spec!r}: @{value} must be a number") from None
        try:
            jobs += [Job(victim, row, int(s)) for s in (seeds.split(",") if sep else ["0"])]
        except ValueError:
            raise SystemExit(f"--jobs {spec!r}: seeds must be integers, e.g. {row}:0,1,2") from None
    return jobs


class Cost(NamedTuple):
    """What a command cost: wall-clock seconds, and the CPU seconds (user + system) of its process and
    threads. Wall time grows with how many jobs share the cores; CPU time hardly does, so the cost table's
    ratios use it (it still depends on the CPU model, which train.json records)."""

    seconds: float
    cpu_seconds: float


def run_logged(command: list[str], log: Path, env: dict[str, str]) -> Cost:
    """Run `command` from the repository root, appending its output to `log`; what it cost."""
    start = time.perf_counter()
    with log.open("a") as out:
        out.write(f"\n$ {' '.join(command)}\n")
        out.flush()
        proc = subprocess.Popen(command, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env)
        try:  # wait4: this child's own resource usage, also while other grid workers run theirs
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:  # interrupted: stop the command, as subprocess.run would
            proc.kill()
            proc.wait()
            raise
        proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"exit {proc.returncode}: {' '.join(command)} (log: {log})")
    return Cost(time.perf_counter() - start, usage.ru_utime + usage.ru_stime)


def extract_weights(ckpt_path: Path, out: Path) -> None:
    """The predictor weights + model config of a training checkpoint (the release layout, no optimizer
    state), written atomically."""
    ckpt = load_checkpoint(ckpt_path, key="robust_grid job checkpoint")
    state = {k: v for k, v in ckpt["state_dict"].items() if k.startswith("predictor.")}
    hparams = {"model_config": ckpt["hyper_parameters"]["model_config"]}
    with atomic_path(out) as tmp:
        torch.save(
            {
                "state_dict": state,
                "hyper_parameters": hparams,
                "epoch": ckpt.get("epoch"),
                "global_step": ckpt.get("global_step"),
            },
            tmp,
        )


def run_job(
    job: Job,
    root: Path,
    attacks: Sequence[str],
    default_stride: int,
    train_extra: Sequence[str],
    eval_extra: Sequence[str],
    threads: int,
    strides: dict[str, int] | None = None,
) -> dict:
    """Train (or resume) and evaluate one job under every attack it has no records of yet; returns its
    result (also in result.json). Attack `name` is evaluated at data.test_stride `strides[name]`
    (default ATTACK_STRIDE), else `default_stride`."""
    strides = ATTACK_STRIDE if strides is None else strides
    d = job.dir(root)
    d.mkdir(parents=True, exist_ok=True)
    result_path = d / "result.json"
    result = read_json(result_path) if result_path.is_file() else None
    if result is not None and all(a in result["attacks"] for a in attacks):
        return result
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    log = d / "job.log"
    trained = job.trained.dir(root)
    weights = trained / "weights.ckpt"
    if not weights.is_file():
        if result is not None and result["attacks"] and job.trained == job:
            raise RuntimeError(
                f"{job.name} has results under {sorted(result['attacks'])} but its weights are gone "
                f"({weights}; weights are not committed): training again would put two trainings in one "
                f"row. Restore weights.ckpt, or delete {d} to run the whole job again"
            )
        if job.trained != job:
            raise RuntimeError(
                f"{job.name} evaluates the weights of {job.trained.name}, which has none yet "
                f"({weights}): list {job.trained.row}:{job.seed} before it in --jobs"
            )
        train(job, d, train_extra, log, env)
    result = result or {
        "job": job.name,
        "victim": job.victim,
        "row": job.row,
        "seed": job.seed,
        "attacks": {},
    }
    result["train"] = json.loads((trained / "train.json").read_text())
    if job.defence_overrides:
        result["defence"] = job.defence_overrides
    for attack in attacks:
        if attack in result["attacks"]:
            continue
        name, _, steps = attack.partition("@")  # opt_init@5: Opt-init with 5 PGD steps
        stride = strides.get(name, default_stride)
        out = d / "eval" / attack
        command = [
            sys.executable,
            "eval.py",
            f"ckpt_path={weights}",
            "data=nuscenes",
            "data.test_split=val",
            f"data.test_stride={stride}",
            f"attacks=[{name}]",
            *([f"+attack_overrides.{name}.steps={int(steps)}"] if steps else []),
            *job.defence_overrides,
            f"hydra.run.dir={out}",
            "eval.records=true",
            "eval.figures=0",
            "logger=none",
            *eval_extra,
        ]
        entry = finished_eval(out, name, command, weights)
        if entry is None:
            cost = run_logged(command, log, env)
            metrics = json.loads((out / "robustness.json").read_text())[name]
            entry = {"metrics": metrics, "seconds": cost.seconds, "cpu_seconds": cost.cpu_seconds}
        result["attacks"][attack] = {**entry, "stride": stride, "command": " ".join(command[1:])}
        atomic_write_text(result_path, json.dumps(result, indent=2))  # after every attack: nothing is lost
    return result


def finished_eval(out: Path, name: str, command: Sequence[str], weights: Path) -> dict | None:
    """The result of an evaluation that finished in `out` but was not yet entered in result.json (the
    grid stopped in between), or None. It counts only if it ran this command's overrides (the
    checkpoint's path aside: a job dir may move) after the weights were last written."""
    robustness, records, overrides = (
        out / "robustness.json",
        out / "records.json",
        out / ".hydra" / "overrides.yaml",
    )
    if not (robustness.is_file() and records.is_file() and overrides.is_file()):
        return None
    if robustness.stat().st_mtime < weights.stat().st_mtime:
        return None
    ran = [o for o in OmegaConf.load(overrides) if not str(o).startswith("ckpt_path=")]
    wanted = [o for o in command[2:] if not o.startswith(("ckpt_path=", "hydra."))]
    metrics = json.loads(robustness.read_text()).get(name)
    if ran != wanted or metrics is None:
        return None
    return {"metrics": metrics, "seconds": metrics.get("seconds"), "reused": True}


def train(job: Job, d: Path, extra: Sequence[str], log: Path, env: dict[str, str]) -> None:
    """Fine-tune the job (resuming from checkpoints/last.ckpt if a run was interrupted), then keep only
    its final predictor weights (`weights.ckpt`) and what it cost (`train.json`)."""
    last, info_path = last_checkpoint(d), d / "train.json"
    command = [
        sys.executable,
        "train.py",
        f"victim={job.victim}",
        f"experiment={job.row}",
        f"seed={job.seed}",
        f"hydra.run.dir={d}",
        "logger=none",
        *extra,
    ]
    if last.is_file():
        command.append(f"ckpt_path={last}")
    cost = run_logged(command, log, env)
    if not last.is_file():  # this job fails; the grid goes on with the others
        raise RuntimeError(f"train.py exited 0 but wrote no {last}: no weights to evaluate (log: {log})")
    steps_done = load_checkpoint(last, key="robust_grid job checkpoint").get("global_step")
    extract_weights(last, d / "weights.ckpt")
    metrics = json.loads((d / "metrics.json").read_text()) if (d / "metrics.json").is_file() else {}
    previous = json.loads(info_path.read_text()) if info_path.is_file() else {}
    info = {
        "command": " ".join(command[1:]),
        "seconds": previous.get("seconds", 0.0) + cost.seconds,
        "optimizer_steps": steps_done,
        "cpu": cpu_model(),
        "val": {k: v for k, v in metrics.items() if k.startswith("val")},
    }
    if "seconds" not in previous or "cpu_seconds" in previous:  # a sum over pieces only if each has it
        info["cpu_seconds"] = previous.get("cpu_seconds", 0.0) + cost.cpu_seconds
    atomic_write_text(info_path, json.dumps(info, indent=2))
    shutil.rmtree(d / "checkpoints")  # optimizer state is not needed once the weights are out


def read_json(path: Path) -> dict:
    """A grid file's JSON, or a ValueError that names the file and how to recover."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(
            f"{path}: unreadable ({err}); delete it and rerun the job: finished training and "
            "evaluations are reused, only what this file recorded is redone"
        ) from None


def finished(root: Path, victim: str) -> list[dict]:
    """Results of the victim's finished jobs, with their records. A job whose files are unreadable is
    left out of the table with a warning naming the file, so one damaged job does not hide the others."""
    out = []
    for path in sorted((root / victim).glob("*/seed*/result.json")):
        try:
            result = read_json(path)
            result["records"] = {
                attack: read_json(path.parent / "eval" / attack / "records.json")[attack.split("@")[0]]
                for attack in result["attacks"]
            }
        except (ValueError, KeyError) as err:
            print(f"[left out of the table] {path.parent}: {err}", file=sys.stderr, flush=True)
            continue
        out.append(result)
    return out


def cpu_cost(trainings: list[dict]) -> dict:
    """Mean CPU seconds of the trainings that recorded them (jobs trained before the grid measured CPU
    time have only wall seconds), how many did, and on which CPU models."""
    measured = [t for t in trainings if "cpu_seconds" in t]
    return {
        "seconds": float(np.mean([t["cpu_seconds"] for t in measured])) if measured else None,
        "jobs": len(measured),
        "of": len(trainings),
        "cpus": sorted({t["cpu"] for t in measured if t.get("cpu")}),
    }


def _mean(*means: np.ndarray) -> np.ndarray:
    return np.mean(means, axis=0)


def table(root: Path, victim: str, replicates: int = bootstrap.DEFAULT_REPLICATES) -> dict:
    """Table C of a victim from its finished jobs: rows x attacks x metrics, mean over seeds with a
    scene-bootstrap CI, the seeds' SD, and the paired difference to Benign under the same attack."""
    results = finished(root, victim)
    rows: dict[str, list[dict]] = {}
    for r in results:
        rows.setdefault(r["row"], []).append(r)
    cells: dict[str, dict] = {}
    for row, jobs in rows.items():
        cells[row] = {
            "seeds": sorted(j["seed"] for j in jobs),
            "train_seconds": float(np.mean([j["train"]["seconds"] for j in jobs])),
            "train_cpu": cpu_cost([j["train"] for j in jobs]),
            "optimizer_steps": jobs[0]["train"]["optimizer_steps"],
        }
        for attack in sorted({a for j in jobs for a in j["records"]}):
            evaluated, base = paired_sets(rows, row, attack)
            recs = [j["records"][attack] for j in evaluated]
            cell: dict = {"seeds": sorted(j["seed"] for j in evaluated)}
            for metric in TABLE_METRICS:
                if metric not in recs[0]:
                    continue
                est = bootstrap.bootstrap(recs, _mean, metric, replicates=replicates)
                per_seed = [float(np.sum(r[metric]) / max(np.sum(r["agents"]), 1)) for r in recs]
                est["seed_sd"] = float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else None
                est["per_seed"] = per_seed
                if base and row != "benign":
                    brecs = [j["records"][attack] for j in base]
                    diff = bootstrap.bootstrap(
                        [*recs, *brecs],
                        bootstrap.over_groups(np.subtract, len(recs), len(brecs)),
                        metric,
                        replicates=replicates,
                    )
                    est["diff_vs_benign"] = {k: diff[k] for k in ("value", "lo", "hi")}
                cell[metric] = est
            cells[row][attack] = cell
    out = {
        "victim": victim,
        "rows": cells,
        "goal": goal(rows, replicates),
        "augmentation": augmentation(rows, replicates),
    }
    (root / victim / "table.json").write_text(json.dumps(out, indent=2))
    (root / victim / "table.md").write_text(markdown(out))
    tradeoff_plot(out, root / victim / "tradeoff.png")
    for attack in sorted({a for c in cells.values() for a in c if a.startswith("adaptive")}):
        tradeoff_plot(out, root / victim / adaptive_plot_name(attack), attacked=attack)  # the goal's attack
    return out


def adaptive_plot_name(attack: str) -> str:
    """tradeoff_adaptive_30.png for adaptive@30: the trade-off under the attack the goal is judged by."""
    return f"tradeoff_{attack.replace('@', '_')}.png"


def benign_of(rows: dict[str, list[dict]], row: str, jobs: list[dict] | None = None) -> list[dict]:
    """The Benign jobs `row` (or its `jobs`) is compared with: every Benign seed (training seeds are
    independent draws), except for a defended Benign, `benign+<defence>`, which is compared with exactly
    the weights it wraps (Benign's jobs of its seeds)."""
    base = rows.get("benign", [])
    if not row.startswith("benign+"):
        return base
    seeds = {j["seed"] for j in (rows[row] if jobs is None else jobs)}
    same = [j for j in base if j["seed"] in seeds]
    return same if len(same) == len(seeds) else []


def paired_sets(rows: dict[str, list[dict]], row: str, attack: str) -> tuple[list[dict], list[dict]]:
    """The row's jobs evaluated under `attack`, and the Benign jobs evaluated under it that they are
    compared with (empty if none). An attack may have run on some seeds only (e.g. the costly adaptive
    evaluation); each cell then rests on those, and says how many."""
    evaluated = [j for j in rows[row] if attack in j["records"]]
    base = [j for j in benign_of(rows, row, evaluated) if attack in j["records"]]
    if row.startswith("benign+") and len(base) != len(evaluated):
        base = []  # a defended Benign is compared with the weights it wraps only
    return evaluated, base


def goal(rows: dict[str, list[dict]], replicates: int, metric: str = "minADE_5") -> dict:
    """Per robust row, against Benign (means over each row's seeds, paired over the same scenes, scene
    bootstrap): the clean cost (C_row - C_benign) / C_benign under `none`, and for each attack the share
    of Benign's attack gain the row removes, (A_benign - A_row) / (A_benign - C_benign), with C_benign
    Benign's clean error on the scenes that attack was scored on (issue goal: >= 50 % of the adaptive
    attack's gain at <= 3 % clean cost)."""
    out: dict[str, dict] = {}
    for row, jobs in rows.items():
        if row == "benign" or not benign_of(rows, row):
            continue
        cell: dict[str, dict] = {}
        evaluated, base = paired_sets(rows, row, "none")
        if evaluated and base:
            cell["clean_cost"] = bootstrap.bootstrap(
                [*(j["records"]["none"] for j in evaluated), *(j["records"]["none"] for j in base)],
                bootstrap.over_groups(bootstrap.relative_change, len(evaluated), len(base)),
                metric,
                replicates=replicates,
            )
        for attack in in_table_order({a for j in jobs for a in j["records"]}):
            evaluated, base = paired_sets(rows, row, attack)
            if attack == "none" or not evaluated or not base:
                continue
            attacked = [j["records"][attack] for j in evaluated]
            benign_attacked = [j["records"][attack] for j in base]
            if f"benign/{metric}" not in benign_attacked[0]:
                continue
            cell[f"gain_removed/{attack}"] = bootstrap.bootstrap(
                [*benign_attacked, *attacked, *(bootstrap.benign_view(r, metric) for r in benign_attacked)],
                bootstrap.over_groups(bootstrap.share_of_gain, len(base), len(evaluated), len(base)),
                metric,
                replicates=replicates,
            )
        out[row] = cell
    return out


def augmentation(
    rows: dict[str, list[dict]], replicates: int, metrics: Sequence[str] = ("minADE_5", "minFDE_5")
) -> dict:
    """Per AUGMENTED pair present (e.g. aug_advdo over benign): the relative change of each metric,
    augmented / base - 1 (means over each row's seeds, paired over the same scenes, scene bootstrap),
    clean and under every attack both rows were evaluated with."""
    out: dict[str, dict] = {}
    for row, base_row in AUGMENTED.items():
        jobs, base = rows.get(row, []), rows.get(base_row, [])
        if not jobs or not base:
            continue
        cell: dict[str, dict] = {}
        for attack in in_table_order({a for j in jobs for a in j["records"]}):
            a = [j["records"][attack] for j in jobs if attack in j["records"]]
            b = [j["records"][attack] for j in base if attack in j["records"]]
            if not b:
                continue
            for metric in metrics:
                if metric in a[0] and metric in b[0]:
                    cell[f"{attack}/{metric}"] = bootstrap.bootstrap(
                        [*a, *b],
                        bootstrap.over_groups(bootstrap.relative_change, len(a), len(b)),
                        metric,
                        replicates=replicates,
                    )
        out[row] = {"base": base_row, "seeds": [len(jobs), len(base)], "change": cell}
    return out


def tradeoff_plot(out: dict, path: Path, attacked: str = "opt_init", metric: str = "minADE_5") -> Path | None:
    """Left: clean vs attacked `metric` per row, 95 % scene-bootstrap CI bars (rows with both attacks).
    Right: the same rows against Benign, paired: clean cost vs share of Benign's `attacked` gain removed,
    with the goal region (>= 50 % removed at <= 3 % clean cost) shaded; the paired CIs are the narrow ones."""
    rows = {r: c for r, c in out["rows"].items() if "none" in c and attacked in c and metric in c["none"]}
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, paired) = plt.subplots(1, 2, figsize=(15, 5.2))
    # tab20 and a marker per ten rows: no two rows of a grid (13 and counting) share colour and marker;
    # each point is labelled with its row's number in the legend (names overlapped once rows crowd)
    palette = plt.get_cmap("tab20").colors
    styles = {row: (palette[i % len(palette)], "osD^v"[(i // 10) % 5]) for i, row in enumerate(rows)}

    def bars(axis, row, x, y, scale=1.0, label=None):
        axis.errorbar(
            scale * x["value"],
            scale * y["value"],
            xerr=[[scale * (x["value"] - x["lo"])], [scale * (x["hi"] - x["value"])]],
            yerr=[[scale * (y["value"] - y["lo"])], [scale * (y["hi"] - y["value"])]],
            fmt=styles[row][1],
            capsize=3,
            color=styles[row][0],
            label=label,
        )
        number = str(list(rows).index(row) + 1)
        axis.annotate(
            number,
            (scale * x["value"], scale * y["value"]),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )

    for number, (row, cell) in enumerate(rows.items(), start=1):
        clean, hit = len(cell["none"]["seeds"]), len(cell[attacked]["seeds"])
        seeds = f"{hit} seed{'s' * (hit > 1)}" + (f"; clean: {clean}" if clean != hit else "")
        bars(ax, row, cell["none"][metric], cell[attacked][metric], label=f"{number}: {row} ({seeds})")
        goal_cell = out.get("goal", {}).get(row, {})
        if "clean_cost" in goal_cell and f"gain_removed/{attacked}" in goal_cell:
            bars(paired, row, goal_cell["clean_cost"], goal_cell[f"gain_removed/{attacked}"], scale=100.0)
    ax.set_xlabel(f"clean {metric} (m)")
    ax.set_ylabel(f"{attacked} {metric} (m)")
    ax.set_title(f"{out['victim']}: clean vs attacked (95 % CI, bootstrap over scenes)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.legend(*ax.get_legend_handles_labels(), loc="center right", fontsize=7)
    paired.fill_between(
        [min(paired.get_xlim()[0], -5.0), 3.0], 50, 100, color="green", alpha=0.08, label="goal"
    )
    paired.axhline(0, color="grey", lw=0.8)
    paired.axvline(0, color="grey", lw=0.8)
    paired.set_ylim(min(paired.get_ylim()[0], -5), max(paired.get_ylim()[1], 60))
    paired.set_xlabel(f"clean cost vs Benign (%, {metric})")
    paired.set_ylabel(f"share of Benign's {attacked} gain removed (%)")
    paired.set_title("against Benign, paired over the same scenes (95 % CI); shaded: the goal", fontsize=9)
    paired.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0, 0.78, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def compare(
    root: Path, victim: str, row: str, reference: str, replicates: int = bootstrap.DEFAULT_REPLICATES
) -> str:
    """Markdown: `row` - `reference` per attack and metric (means over each row's seeds), paired over the
    same scenes, 95 % scene-bootstrap CI; e.g. the pilot's fast recipe against PGD-10. Either may be
    `<victim>:<row>`, a row of another victim on the same scenes (the AgentFormer pilot's two arms)."""
    jobs: dict[str, list[dict]] = {}
    for name in (row, reference):
        owner, _, wanted = name.rpartition(":")
        jobs[name] = [r for r in finished(root, owner or victim) if r["row"] == wanted]
        if not jobs[name]:
            raise SystemExit(f"--compare: no finished jobs of {wanted} for {owner or victim}")
    lines = [
        f"# {victim}: {row} ({len(jobs[row])} seeds) - {reference} ({len(jobs[reference])} seeds)",
        "",
        "Paired over the same scenes, 95 % CI by a bootstrap over scenes; negative: lower error than the "
        "reference.",
        "",
        "| attack | " + " | ".join(TABLE_METRICS) + " |",
        "|---|" + "---|" * len(TABLE_METRICS),
    ]
    for attack in in_table_order({a for j in jobs[row] for a in j["records"]}):
        if not all(attack in j["records"] for j in jobs[row] + jobs[reference]):
            continue
        a = [j["records"][attack] for j in jobs[row]]
        b = [j["records"][attack] for j in jobs[reference]]
        cells = []
        for metric in TABLE_METRICS:
            if metric not in a[0]:
                cells.append("-")
                continue
            d = bootstrap.bootstrap(
                [*a, *b], bootstrap.over_groups(np.subtract, len(a), len(b)), metric, replicates=replicates
            )
            cells.append(f"{_fmt(metric, d['value'])} [{_fmt(metric, d['lo'])}, {_fmt(metric, d['hi'])}]")
        lines.append(f"| {attack} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    (root / victim / f"compare_{row}_vs_{reference}.md".replace(":", "--")).write_text(text)
    return text


def _fmt(metric: str, value: float) -> str:
    return f"{100 * value:.1f} %" if metric.startswith(("MR", "ORR")) else f"{value:.3f}"


def markdown(out: dict) -> str:
    lines = [
        f"# Table C: {out['victim']} (strided val subset, attacked scenes, 30 PGD steps)",
        "",
        "Mean over seeds [95 % CI, bootstrap over scenes]; (difference to Benign under the same attack, "
        "paired over the same scenes [95 % CI]); seed SD in the last column. `python -m "
        f"benchmarks.robust_grid --victim {out['victim']} --table` rebuilds this from the job results. "
        "Paper: its Table C for AgentFormer (full size, whole val, trained to convergence), its Table 1 "
        "(benign model) for Trajectron++.",
        "",
        "| row | seeds | attack | "
        + " | ".join(TABLE_METRICS)
        + " | seed SD of minADE_5 | paper (ADE / FDE) |",
        "|---|---|---|" + "---|" * len(TABLE_METRICS) + "---|---|",
    ]
    for row, cell in out["rows"].items():
        for attack in in_table_order(set(cell) - {"seeds", "train_seconds", "train_cpu", "optimizer_steps"}):
            seeds = len(cell[attack]["seeds"])
            parts = []
            for metric in TABLE_METRICS:
                if metric not in cell[attack]:
                    parts.append("-")
                    continue
                e = cell[attack][metric]
                text = f"{_fmt(metric, e['value'])} [{_fmt(metric, e['lo'])}, {_fmt(metric, e['hi'])}]"
                if "diff_vs_benign" in e:
                    d = e["diff_vs_benign"]
                    text += (
                        f" ({_fmt(metric, d['value'])} [{_fmt(metric, d['lo'])}, {_fmt(metric, d['hi'])}])"
                    )
                parts.append(text)
            sd = cell[attack].get("minADE_5", {}).get("seed_sd")
            paper = paper_numbers(out["victim"]).get((row, attack))
            lines.append(
                f"| {row} | {seeds} | {attack} | "
                + " | ".join(parts)
                + f" | {'-' if sd is None else f'{sd:.3f}'} | "
                + (f"{paper[0]:.2f} / {paper[1]:.2f}" if paper else "-")
                + " |"
            )
    goal_rows = out.get("goal", {})
    attacks = in_table_order({k.split("/", 1)[1] for c in goal_rows.values() for k in c if k != "clean_cost"})
    if goal_rows:
        lines += [
            "",
            "Against Benign (paired over the same scenes, 95 % scene-bootstrap CI): clean cost = C_row / "
            "C_benign - 1 of minADE_5 without attack; gain removed = (A_benign - A_row) / (A_benign - "
            "C_benign) under each attack, C_benign on the scenes that attack scored (goal: >= 50 % of the "
            "adaptive attack's gain at <= 3 % clean cost).",
            "",
            "| row | clean cost | " + " | ".join(f"gain removed, {a}" for a in attacks) + " |",
            "|---|---:|" + "---:|" * len(attacks),
        ]
        for row, cell in goal_rows.items():
            parts = [
                percent_ci(e) if e else "-"
                for e in [cell.get("clean_cost"), *(cell.get(f"gain_removed/{a}") for a in attacks)]
            ]
            lines.append(f"| {row} | " + " | ".join(parts) + " |")
    if out.get("augmentation"):
        lines += augmentation_markdown(out)
    lines += [
        "",
        "Training cost of the fine-tuning, mean over seeds (same optimizer steps): wall seconds, which grow "
        "with how many jobs shared the cores (so their ratio mixes loads), and CPU seconds (user + system "
        "of train.py, one thread), which hardly do, over the seeds that recorded them (jobs trained before "
        "the grid measured CPU time have wall seconds only).",
        "",
        "| row | optimizer steps | wall seconds | wall / benign | CPU seconds (seeds) | CPU / benign |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    benign_wall = out["rows"].get("benign", {}).get("train_seconds")
    benign_cpu = out["rows"].get("benign", {}).get("train_cpu", {}).get("seconds")
    cpus: set[str] = set()
    for row, cell in out["rows"].items():
        trained, defence, _ = split_row(row)
        if defence is not None:
            lines.append(f"| {row} | - | - (test-time defence on {trained}'s weights) | - | - | - |")
            continue
        cpu = cell.get("train_cpu") or {}
        cpus.update(cpu.get("cpus", []))
        measured = f"{cpu['seconds']:.0f} ({cpu['jobs']} of {cpu['of']})" if cpu.get("seconds") else "-"
        ratio = f"{cpu['seconds'] / benign_cpu:.2f}" if benign_cpu and cpu.get("seconds") else "-"
        wall = f"{cell['train_seconds']:.0f} | " + (
            f"{cell['train_seconds'] / benign_wall:.2f}" if benign_wall else "-"
        )
        lines.append(f"| {row} | {cell['optimizer_steps']} | {wall} | {measured} | {ratio} |")
    if cpus:
        lines += ["", "CPU seconds measured on: " + "; ".join(sorted(cpus)) + "."]
    return "\n".join(lines) + "\n"


def augmentation_markdown(out: dict) -> list[str]:
    """The augmentation table: relative change of each augmented row against the row it augments."""
    pairs = out["augmentation"]
    columns = in_table_order({k.split("/")[0] for p in pairs.values() for k in p["change"]})
    lines = [
        "",
        "Augmentation: change of minADE_5 (minFDE_5) from adding AdvDO augmentation, augmented / base - 1, "
        "paired over the same scenes, 95 % scene-bootstrap CI (negative: augmentation lowers the error).",
        "",
        "| row | over | seeds | " + " | ".join(columns) + " |",
        "|---|---|---|" + "---:|" * len(columns),
    ]
    for row, pair in pairs.items():
        parts = []
        for attack in columns:
            texts = [
                percent_ci(e)
                for e in (pair["change"].get(f"{attack}/{m}") for m in ("minADE_5", "minFDE_5"))
                if e
            ]
            parts.append(" (".join(texts) + (")" if len(texts) > 1 else "") if texts else "-")
        seeds = f"{pair['seeds'][0]} vs {pair['seeds'][1]}"
        lines.append(f"| {row} | {pair['base']} | {seeds} | " + " | ".join(parts) + " |")
    paper = PAPER_AUGMENTATION.get(out["victim"].split("_")[0])
    if paper:
        (a0, f0), (a1, f1) = paper
        clean = f"{100 * (a1 / a0 - 1):+.1f} % ({100 * (f1 / f0 - 1):+.1f} %)"
        parts = [clean if attack == "none" else "-" for attack in columns]
        lines.append("| paper (AgentFormer, full size, clean) | benign | - | " + " | ".join(parts) + " |")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--victim", required=True, help="a conf/victim option")
    parser.add_argument("--jobs", nargs="*", default=[], help="row:seed,seed,... (rows: conf/experiment)")
    parser.add_argument("--root", type=Path, default=DEFAULT_GRID, help="grid directory")
    parser.add_argument("--attacks", nargs="+", default=list(ATTACKS), help="eval.py attack names")
    parser.add_argument("--stride", type=int, default=4, help="data.test_stride of the evaluation")
    parser.add_argument(
        "--attack-stride",
        action="append",
        default=[],
        metavar="NAME=K",
        help=f"data.test_stride for one attack (default {ATTACK_STRIDE})",
    )
    parser.add_argument("--workers", type=int, default=2, help="jobs side by side (one thread each)")
    parser.add_argument("--hours", type=float, default=2.5, help="start no job after this much wall time")
    parser.add_argument("--train-override", action="append", default=[], help="extra train.py override")
    parser.add_argument("--eval-override", action="append", default=[], help="extra eval.py override")
    parser.add_argument("--table", action="store_true", help="only rebuild the table from finished jobs")
    parser.add_argument(
        "--compare",
        nargs=2,
        metavar=("ROW", "REFERENCE"),
        help="paired differences of two rows (the pilot); <victim>:<row> names another victim's row",
    )
    args = parser.parse_args(argv)
    if not (ROOT / "conf" / "victim" / f"{args.victim}.yaml").is_file():
        options = sorted(p.stem for p in (ROOT / "conf" / "victim").glob("*.yaml"))
        raise SystemExit(f"--victim {args.victim!r}: no conf/victim/{args.victim}.yaml; options: {options}")
    jobs = parse_jobs(args.victim, args.jobs)
    strides = dict(ATTACK_STRIDE)
    for spec in args.attack_stride:
        name, eq, k = spec.partition("=")
        if not eq or not k.isdigit() or int(k) < 1:
            raise SystemExit(f"--attack-stride {spec!r}: expected NAME=K with K a positive integer")
        strides[name] = int(k)
    start = time.monotonic()
    failed: list[str] = []

    def work(job: Job) -> None:
        if time.monotonic() - start > args.hours * 3600:
            print(f"[skip] {job.name}: past --hours {args.hours}", flush=True)
            return
        print(f"[start] {job.name} at {time.strftime('%H:%M')}", flush=True)
        job_start = time.monotonic()
        try:
            run_job(
                job, args.root, args.attacks, args.stride, args.train_override, args.eval_override, 1, strides
            )
        except Exception as err:  # any job's failure (a failed command, a damaged result file) is its own
            print(f"[failed] {job.name}: {type(err).__name__}: {err}", flush=True)
            failed.append(job.name)
            return
        table(args.root, args.victim)
        took, total = (time.monotonic() - job_start) / 60, (time.monotonic() - start) / 60
        print(f"[done] {job.name} in {took:.1f} min (the grid has run {total:.1f} min)", flush=True)

    with ThreadPoolExecutor(max_workers=max(args.workers, 1)) as pool:
        list(pool.map(work, jobs))
    if args.compare:
        print(compare(args.root, args.victim, *args.compare))
    elif args.table or not jobs:
        print(markdown(table(args.root, args.victim)))
    if failed:
        names = ", ".join(failed)
        raise SystemExit(f"{len(failed)} of {len(jobs)} jobs failed (see [failed] above): {names}")


if __name__ == "__main__":
    main()
