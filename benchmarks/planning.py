"""Prediction-planning case study (AdvDO Table 2): planners driving on attacked predictions.

python -m benchmarks.planning ckpt_path=pretrained/agentformer_small_dlow_nuscenes_map.ckpt data=nuscenes \\
    data.test_split=val [planner=mpc] [loop=closed] [attacks=[none,opt_init,sequential]] [num_scenes=150]

Every planner of `planners` (or the one `planner`) drives the ego of every selected scene in every loop
of `loop` (`planning.rollout`), on the benign scene (`none`) and on each attack's scene: single-frame
attacks (Opt-init) in the open loop, consecutive-frame attacks (`sequential`, L_p = `num_frames`) in the
closed loop. Attacks run once per batch and serve every planner. Writes planning.json (counts per
planner x loop x attack, per-scene records, the selected scenes, wall times), planning.md (the paper's
Table 2 layout, benign vs attacked) and figures/ (first collisions and off-road events; also in
TensorBoard) in the run dir.

Figures: the first `figures` collisions and off-road events of each benign run, and of each attacked
run the first ones that the benign run of the same planner and loop does not have.

Counts (`planning.rollout.events`): at-fault collisions (nuPlan's classification; the headline), all
collisions, those with the adversary, rear-end ones, off road (footprint corners every 0.1 s), hard
braking; each with a 95 % bootstrap CI over nuScenes scenes (the scenarios of one scene are resampled
together, `trainers.bootstrap`), and every attacked count's change from the benign count of the same
planner and loop with a paired CI (the same scenarios, the same replicate weights). The open loop covers
frames c .. c + T, the closed loop c - L_p + 1 .. c + T - L_p + 1: their counts are not comparable.

Scenario selection (deterministic, docs/planners.md): records of the split, with H + L_p - 1 history
frames, whose adversarial agent (the attacks' `agent: closest` rule) is the same with the full and the
last H history steps and that have an ego (`planning.ego.select_ego`, observed at every frame). Per
nuScenes scene, records in order of the ego's distance to the adversary (ties: the earliest frame), each
kept if its current frame is `scene_separation` frames or more from those kept before; then every
scene's first record (scenes in name order), every scene's second, ...; the first `num_scenes`.
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from hydra.utils import instantiate  # noqa: E402
from omegaconf import DictConfig, OmegaConf, open_dict  # noqa: E402
from torch import Tensor, nn  # noqa: E402

from advdo.scenes import NoAttack, eligible_agents  # noqa: E402
from data.batch import DRIVABLE, SceneBatch  # noqa: E402
from data.datamodule import datamodule_from_config  # noqa: E402
from data.scenes import SceneDataset  # noqa: E402
from data.tables import read_table  # noqa: E402
from eval import CONF, attack_configs, build_predictor, tensorboard_logger  # noqa: E402
from models.checkpoint import exit_on_checkpoint_error  # noqa: E402
from planning.ego import ego_candidates, select_ego  # noqa: E402
from planning.geometry import CAR_SIZE, box_corners  # noqa: E402
from planning.rollout import COLLISION_TYPES, Rollout, World, events, simulate  # noqa: E402
from trainers.bootstrap import bootstrap  # noqa: E402

log = logging.getLogger(__name__)
LOOPS = ("open", "closed")
PAPER = {  # Table 2, attacked, out of 150 scenes (off-road: the rule-based planner never leaves the road)
    ("rule_based", "open"): (26, 0),
    ("mpc", "open"): (10, 43),
    ("rule_based", "closed"): (12, 0),
    ("mpc", "closed"): (7, 23),
}


def last_window(batch: SceneBatch, h: int) -> SceneBatch:
    """The batch seen with its last h history steps only (agents unobserved there are left out)."""
    hist_mask = batch.hist_mask[:, :, -h:]
    present = batch.agent_mask & hist_mask.any(-1)
    return batch.replace(
        hist=batch.hist[:, :, -h:],
        hist_mask=hist_mask & present[..., None],
        heading=batch.heading[:, :, -h:],
        fut_mask=batch.fut_mask & present[..., None],
        agent_mask=present,
        pred_mask=batch.pred_mask & present,
    )


def select_scenes(
    dataset: SceneDataset, num_scenes: int, hist_len: int, batch_size: int, separation: int
) -> tuple[list[int], list[dict]]:
    """Record indices of the selected scenarios and their description (module docstring)."""
    rule = NoAttack(agent="closest")  # the attacks' adversary rule; it never calls the predictor
    found: dict[str, list[tuple[float, int, int]]] = defaultdict(list)
    for lo in range(0, len(dataset), batch_size):
        idx = list(range(lo, min(lo + batch_size, len(dataset))))
        batch = dataset.collate(idx)
        maybe = eligible_agents(batch).any(-1) & ego_candidates(batch).any(-1)
        maybe &= batch.pred_mask.sum(-1) >= 2
        if not bool(maybe.any()):
            continue
        rows = maybe.nonzero().flatten()
        batch = batch.index(rows)
        adv_long = rule(None, batch).adv_index
        adv_short = rule(None, last_window(batch, hist_len)).adv_index
        ego = select_ego(batch, adv_long)
        ok = (adv_long >= 0) & (adv_long == adv_short) & (ego >= 0)
        r = torch.arange(batch.batch_size)
        dist = (batch.current[r, ego.clamp(min=0)] - batch.current[r, adv_long.clamp(min=0)]).norm(dim=-1)
        for i in ok.nonzero().flatten().tolist():
            found[batch.scene_name[i]].append(
                (round(float(dist[i]), 3), int(batch.frame[i]), idx[int(rows[i])])
            )
    # per scene: nearest ego-adversary pairs first, current frames at least `separation` frames apart
    kept: dict[str, list[tuple[float, int, int]]] = {}
    for name, options in found.items():
        chosen: list[tuple[float, int, int]] = []
        for option in sorted(options):
            if all(abs(option[1] - c[1]) >= separation for c in chosen):
                chosen.append(option)
        kept[name] = chosen
    order = [(rank, name) for name, chosen in kept.items() for rank in range(len(chosen))]
    order.sort()
    if len(order) < num_scenes:
        log.warning("only %d scenarios qualify (num_scenes=%d)", len(order), num_scenes)
    info = []
    for rank, name in order[:num_scenes]:
        dist, frame, record = kept[name][rank]
        info.append({"scene": name, "frame": frame, "record": record, "ego_adv_distance": dist})
    return [i["record"] for i in info], info


def box_sizes(source: Any, split: str) -> dict[tuple[str, int], tuple[float, float]]:
    """(scene, track id) -> median (length, width) of the labelled boxes (nuScenes labels); {} otherwise."""
    files = getattr(source, "label_files", None)
    if files is None:
        return {}
    sizes = {}
    for path in files(split):
        table, _ = read_table(path, 18, text_columns=(2,))
        for track in np.unique(table[:, 1]):
            rows = table[table[:, 1] == track]
            sizes[(path.stem, int(track))] = (float(np.median(rows[:, 12])), float(np.median(rows[:, 10])))
    return sizes


def batch_sizes(batch: SceneBatch, sizes: dict) -> Tensor:
    """[B, N, 2] (length, width) of the batch's agents; CAR_SIZE where unknown."""
    b, n = batch.agent_mask.shape
    out = torch.tensor(CAR_SIZE).repeat(b, n, 1)
    if batch.agent_id is None:
        return out
    for i in range(b):
        for j in range(n):
            key = (batch.scene_name[i], int(batch.agent_id[i, j]))
            if key in sizes:
                out[i, j] = torch.tensor(sizes[key])
    return out


def planner_configs(cfg: DictConfig) -> dict[str, DictConfig]:
    """Planner name -> config node (interpolations resolved against cfg.data)."""
    if cfg.get("planner") is not None:
        try:
            name = HydraConfig.get().runtime.choices["planner"]
        except ValueError:  # composed without Hydra's runtime (tests)
            name = "planner"
        nodes = {name: OmegaConf.to_container(cfg.planner)}
    else:
        files = sorted(p.stem for p in (CONF / "planner").glob("*.yaml"))
        names = list(cfg.planners or [])
        if not names:
            raise ValueError(f"planners: empty; list at least one of {files}")
        unknown = [n for n in names if n not in files]
        if unknown:
            raise ValueError(f"planners: unknown {unknown}; choose from the files of conf/planner: {files}")
        nodes = {n: OmegaConf.to_container(OmegaConf.load(CONF / "planner" / f"{n}.yaml")) for n in names}
    data = OmegaConf.to_container(cfg.data, resolve=True)
    return {n: OmegaConf.create({"data": data, "planner": node}).planner for n, node in nodes.items()}


def loops(cfg: DictConfig) -> list[str]:
    value = cfg.loop
    names = [value] if isinstance(value, str) else list(value)
    bad = [n for n in names if n not in LOOPS]
    if bad or not names:
        raise ValueError(f"loop must be one of {LOOPS} or a list of them, got {value}")
    return names


def run_key(planner: str, loop: str, attack: str) -> str:
    return f"{planner}/{loop}/{attack}"


def plot_event(world: World, rollout: Rollout, ev: dict, b: int, kind: str, title: str) -> plt.Figure:
    """The scene of an event on the map: ego green, adversarial agent red, others blue, the event circled."""
    start, steps = rollout.start, rollout.states.shape[1] - 1
    t_event = float(ev["collision_time"][b] if kind == "collision" else ev["offroad_time"][b])
    j = min(int(round(t_event / world.batch.dt)), steps)
    ego = rollout.states[b].cpu()
    fig, ax = plt.subplots(figsize=(6, 6))
    centre = ego[j, :2].numpy()
    lo, hi = centre - 30, centre + 30
    maps = world.batch.maps
    if maps is not None:
        rows, cols = (int(v) for v in maps.size[b])
        drivable = maps.image[b, DRIVABLE, :rows, :cols].float().cpu().numpy()
        x0, y0 = (float(v) for v in maps.corner[b])
        extent = (x0, x0 + rows / maps.scale, y0, y0 + cols / maps.scale)
        ax.imshow(drivable.T, origin="lower", extent=extent, cmap="Greys", alpha=0.3, vmin=0, vmax=255)
    frames = slice(0, start + steps + 1)
    for n in world.batch.agent_mask[b].nonzero().flatten().tolist():
        if n == int(world.ego[b]):
            continue
        colour = "tab:red" if n == int(world.adv[b]) else "tab:blue"
        seen = world.mask[b, n, frames].cpu().numpy()
        path = world.track[b, n, frames].cpu().numpy()
        ax.plot(path[seen, 0], path[seen, 1], "-", color=colour, lw=1.2, alpha=0.8)
        if seen.any():
            ax.plot(*path[seen][0], "x", color=colour, ms=4)
        if bool(world.mask[b, n, start + j]):
            box = box_corners(world.track[b, n, start + j], world.heading[b, n, start + j], world.sizes[b, n])
            ax.fill(*box.cpu().numpy().T, color=colour, alpha=0.6)
    logged = world.track[b, int(world.ego[b]), frames].cpu().numpy()
    ax.plot(logged[:, 0], logged[:, 1], ":", color="tab:green", lw=1.0, label="ego, logged")
    ax.plot(ego[:, 0], ego[:, 1], "-o", color="tab:green", lw=2.0, ms=2.5, label="ego, driven (x: start)")
    ax.plot(*logged[0], "x", color="tab:green", ms=5)
    box = box_corners(ego[j, :2], ego[j, 2], world.sizes[b, int(world.ego[b])].cpu())
    ax.fill(*box.numpy().T, color="tab:green", alpha=0.8)
    if kind == "collision":
        other = int(ev["collision_agent"][b])
        spot = (ego[j, :2] + world.track[b, other, start + j].cpu()) / 2
    else:
        spot = ego[j, :2]
    ax.add_patch(plt.Circle(spot.numpy(), 4.0, fill=False, color="red", lw=2.5))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=7)
    ax.set_title(
        f"{title}\n{world.batch.scene_name[b]} @ frame {int(world.batch.frame[b])}: {kind} at "
        f"t = {t_event:.1f} s",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Run the case study (module docstring); writes the outputs in paths.output_dir."""
    wall = time.perf_counter()
    seed = cfg.get("seed") or 0
    L.seed_everything(seed)
    out = Path(cfg.paths.output_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    if cfg.num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {cfg.num_scenes}")
    lp = int(cfg.num_frames)
    if lp < 2:
        raise ValueError(f"num_frames (L_p of the closed loop) must be >= 2, got {lp}")
    loop_names = loops(cfg)
    planners = {n: instantiate(c) for n, c in planner_configs(cfg).items()}
    attack_nodes = attack_configs(cfg)
    attacks = {n: instantiate(c) for n, c in attack_nodes.items()}
    frames_of = {n: getattr(a, "num_frames", 1) for n, a in attacks.items()}
    bad = {n: f for n, f in frames_of.items() if f not in (1, lp)}
    if bad:
        raise ValueError(
            f"attacks: {bad} have num_frames other than 1 or num_frames={lp} (the closed loop's L_p)"
        )
    plan_rows = {  # the rows of each loop: the benign one and the attacks that apply to it
        "open": [n for n in attacks if frames_of[n] == 1],
        "closed": [n for n in attacks if frames_of[n] == lp or isinstance(attacks[n], NoAttack)],
    }
    for rows in plan_rows.values():  # the benign row first: attacked figures show what the attack changed
        rows.sort(key=lambda n: not isinstance(attacks[n], NoAttack))
    predictor: nn.Module = build_predictor(cfg).eval()
    h = int(cfg.data.hist_len)
    long_cfg = copy.deepcopy(cfg)
    with open_dict(long_cfg):
        long_cfg.data.hist_len = h + lp - 1
    data_cfg = long_cfg.data
    split = cfg.eval.split
    if split not in ("test", "val"):
        raise ValueError(f"eval.split must be test or val, got {split!r}")
    datamodule = datamodule_from_config(data_cfg, cfg.paths.cache_dir, seed=seed)
    dataset = datamodule.dataset(split)
    batch_size = int(cfg.data.eval_batch_size or cfg.data.batch_size)
    t0 = time.perf_counter()
    if cfg.scene_separation < 1:
        raise ValueError(f"scene_separation must be >= 1 frame, got {cfg.scene_separation}")
    picked, scenes = select_scenes(dataset, int(cfg.num_scenes), h, batch_size, int(cfg.scene_separation))
    selection_seconds = time.perf_counter() - t0
    source = instantiate(data_cfg.source)
    sizes = box_sizes(source, split)
    split_name = getattr(source, "splits", {}).get(split, split)
    log.info(
        "%d scenes selected from %d records (split %s) in %.0f s",
        len(picked),
        len(dataset),
        split_name,
        selection_seconds,
    )
    tb = tensorboard_logger(cfg)
    k = int(cfg.data.num_samples)
    steps = int(cfg.data.fut_len)
    long_h = h + lp - 1
    starts = {"open": long_h - 1, "closed": h - 1}
    records: list[dict] = []
    seconds: dict[str, float] = defaultdict(float)
    figure_counts: dict[str, int] = defaultdict(int)
    adv_mismatch: dict[str, int] = defaultdict(int)
    for lo in range(0, len(picked), batch_size):
        idx = picked[lo : lo + batch_size]
        batch = dataset.collate(idx)
        adv = NoAttack(agent="closest")(None, batch).adv_index
        ego = select_ego(batch, adv)
        base = World.from_batch(batch, ego, adv, h, batch_sizes(batch, sizes))
        ids = (
            batch.agent_id
            if batch.agent_id is not None
            else torch.arange(batch.num_agents).expand(len(idx), -1)
        )
        worlds: dict[str, World] = {}
        for name, attack in attacks.items():
            if not any(name in plan_rows[loop] for loop in loop_names):
                continue
            if isinstance(attack, NoAttack):
                worlds[name] = base
                continue
            t1 = time.perf_counter()
            inputs = last_window(batch, h) if frames_of[name] == 1 else batch
            result = attack(predictor, inputs)
            seconds[f"attack/{name}"] += time.perf_counter() - t1
            adv_mismatch[name] += int((result.adv_index != adv).sum())
            worlds[name] = base.with_history(result.batch.hist, result.batch.heading)
        benign_events: dict[tuple[str, str], dict] = {}
        for pname, planner in planners.items():
            for loop in loop_names:
                for name in plan_rows[loop]:
                    world = worlds[name]
                    key = run_key(pname, loop, name)
                    torch.manual_seed(seed)
                    t1 = time.perf_counter()
                    rollout = simulate(world, predictor, planner, starts[loop], steps, loop == "closed", k)
                    seconds[key] += time.perf_counter() - t1
                    ev = events(world, rollout)
                    shift = (world.track - base.track).norm(dim=-1).amax(-1)  # [B, N]
                    adv_shift = shift[torch.arange(len(idx)), adv.clamp(min=0)]
                    records += scene_records(
                        key,
                        batch,
                        ids,
                        ego,
                        adv,
                        ev,
                        rollout.predictor_calls,
                        adv_shift,
                        starts[loop] - (long_h - 1),
                    )
                    if isinstance(attacks[name], NoAttack):
                        benign_events[(pname, loop)] = ev
                    benign = benign_events.get((pname, loop))
                    for kind in ("collision", "offroad"):
                        # attacked runs: the events the attack caused (not in the benign run)
                        shown = ev[kind] if benign is None or benign is ev else ev[kind] & ~benign[kind]
                        for i in shown.nonzero().flatten().tolist():
                            tag = f"{key}/{kind}"
                            if figure_counts[tag] >= int(cfg.figures):
                                break
                            figure_counts[tag] += 1
                            fig = plot_event(world, rollout, ev, i, kind, f"{pname}, {loop} loop, {name}")
                            stem = f"planning_{pname}_{loop}_{name}_{kind}_{figure_counts[tag]}"
                            fig.savefig(out / "figures" / f"{stem}.png", dpi=110)
                            if tb is not None:
                                tb.experiment.add_figure(f"planning/{tag}/{figure_counts[tag]}", fig)
                            plt.close(fig)
        log.info("batch %d/%d done", lo // batch_size + 1, (len(picked) + batch_size - 1) // batch_size)
    summary = summarise(records, len(picked))
    intervals = count_intervals(records, plan_rows, seed=seed)
    result = {
        "model": cfg.ckpt_path or f"{cfg.model._target_} (no checkpoint)",
        "data": {"name": cfg.data.name, "split": split_name, "hist_len": h, "num_frames": lp, "steps": steps},
        "planners": {n: OmegaConf.to_container(c) for n, c in planner_configs(cfg).items()},
        "attacks": {n: OmegaConf.to_container(c, resolve=True) for n, c in attack_nodes.items()},
        "runs": summary,
        "intervals": intervals,
        "frames": {
            loop: [starts[loop] - (long_h - 1), starts[loop] - (long_h - 1) + steps] for loop in loop_names
        },
        "scenes": scenes,
        "adversary_mismatches": dict(adv_mismatch),
        "seconds": {**dict(seconds), "selection": selection_seconds, "total": time.perf_counter() - wall},
        "records": records,
    }
    (out / "planning.json").write_text(json.dumps(result, indent=2))
    (out / "planning.md").write_text(markdown(result, list(planners), loop_names, plan_rows))
    if tb is not None:
        tb.experiment.flush()
    print((out / "planning.md").read_text())
    print(f"Planning outputs: {out.resolve()} (planning.json, planning.md, figures/, tensorboard/)")
    return result


def scene_records(
    key: str,
    batch: SceneBatch,
    ids: Tensor,
    ego: Tensor,
    adv: Tensor,
    ev: dict[str, Tensor],
    calls: int,
    adv_shift: Tensor | None = None,
    first_frame: int = 0,
) -> list[dict]:
    """planning.json's record of every scene of one run (agent indices given as track ids `ids`;
    `adv_shift` [B]: how far the run's world moved the adversary from its recorded track, m; `first_frame`:
    the rollout's start relative to the current frame)."""
    records = []
    for i in range(batch.batch_size):
        agent = int(ev["collision_agent"][i])
        kind = int(ev["collision_type"][i])
        records.append(
            {
                "run": key,
                "scene": batch.scene_name[i],
                "frame": int(batch.frame[i]),
                "ego_id": int(ids[i, ego[i]]),
                "adv_id": int(ids[i, adv[i]]),
                "collision": bool(ev["collision"][i]),
                "collision_time": None if agent < 0 else float(ev["collision_time"][i]),
                "collision_agent_id": None if agent < 0 else int(ids[i, agent]),
                "collision_adv": bool(ev["collision_adv"][i]),
                "collision_rear": bool(ev["collision_rear"][i]),
                "collision_type": COLLISION_TYPES[kind] if kind >= 0 else None,
                "at_fault": bool(ev["collision_at_fault"][i]),
                "at_fault_time": float(ev["at_fault_time"][i]) if ev["collision_at_fault"][i] else None,
                "at_fault_adv": bool(ev["at_fault_adv"][i]),
                "offroad": bool(ev["offroad"][i]),
                "offroad_time": float(ev["offroad_time"][i]) if ev["offroad"][i] else None,
                "hard_brake": bool(ev["hard_brake"][i]),
                "min_acc": round(float(ev["min_acc"][i]), 3),
                "predictor_calls": calls,
                "adv_shift": 0.0 if adv_shift is None else round(float(adv_shift[i]), 4),
                "first_frame": first_frame,
            }
        )
    return records


COUNTED = {  # summary key -> record field
    "at_fault": "at_fault",
    "at_fault_adv": "at_fault_adv",
    "collisions": "collision",
    "collisions_adv": "collision_adv",
    "collisions_rear": "collision_rear",
    "offroad": "offroad",
    "hard_brake": "hard_brake",
}


def count_intervals(records: list[dict], plan_rows: dict, seed: int = 0, level: float = 0.95) -> dict:
    """Per run and count: the count with its bootstrap CI over nuScenes scenes (`trainers.bootstrap`: the
    share of scenarios, resampled by scene, times the number of scenarios); per attacked run also the
    paired change from the benign run of the same planner and loop ("change": the same scenarios and
    replicate weights in both)."""
    by_run: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        by_run[r["run"]].append(r)

    def rows(run: list[dict], field: str) -> dict:
        return {
            "scene": [r["scene"] for r in run],
            "agents": [1.0] * len(run),
            "x": [float(r[field]) for r in run],
        }

    out: dict[str, dict] = {}
    for key, run in by_run.items():
        planner, loop, attack = key.split("/")
        n = len(run)
        benign = next((by_run.get(f"{planner}/{loop}/{b}") for b in plan_rows.get(loop, [])[:1]), None)
        paired = (
            benign is not None
            and benign is not run
            and [r["scene"] for r in benign] == [r["scene"] for r in run]
        )
        cell: dict[str, dict] = {}
        for name, field in COUNTED.items():
            ci = bootstrap([rows(run, field)], lambda m, n=n: m * n, "x", seed=seed, level=level)
            entry = {"count": round(ci["value"]), "lo": ci["lo"], "hi": ci["hi"]}
            if paired:
                diff = bootstrap(
                    [rows(run, field), rows(benign, field)],
                    lambda a, b, n=n: (a - b) * n,
                    "x",
                    seed=seed,
                    level=level,
                )
                entry["change"] = {"value": round(diff["value"]), "lo": diff["lo"], "hi": diff["hi"]}
            cell[name] = entry
        cell["scenes"] = len({r["scene"] for r in run})
        out[key] = cell
    return out


def summarise(records: list[dict], scenes: int) -> dict[str, dict]:
    runs: dict[str, dict] = {}
    for r in records:
        s = runs.setdefault(
            r["run"],
            {
                "scenes": 0,
                "collisions": 0,
                "collisions_adv": 0,
                "collisions_rear": 0,
                "offroad": 0,
                "hard_brake": 0,
            },
        )
        s["scenes"] += 1
        s["collisions"] += r["collision"]
        s["collisions_adv"] += r["collision_adv"]
        s["collisions_rear"] += r["collision_rear"]
        s["at_fault"] = s.get("at_fault", 0) + r["at_fault"]
        s["at_fault_adv"] = s.get("at_fault_adv", 0) + r["at_fault_adv"]
        s["offroad"] += r["offroad"]
        s["hard_brake"] += r["hard_brake"]
    return runs


def markdown(result: dict, planners: list[str], loop_names: list[str], plan_rows: dict) -> str:
    """Table 2 layout: rows collisions / off road (/ hard braking), columns loop x planner; benign ->
    attacked in every cell, the paper's attacked numbers beside."""
    runs = result["runs"]
    cols = [(loop, p) for loop in loop_names for p in planners]
    head = " | ".join(f"{loop}-loop {p}" for loop, p in cols)
    lines = [
        "# Planner case study (AdvDO Table 2 layout)",
        "",
        f"model: {result['model']}; data: {result['data']['name']} {result['data']['split']}, "
        f"{len(result['scenes'])} scenes; closed loop: L_p = {result['data']['num_frames']}",
        "",
        "Cells: benign -> attacked (the attack of the loop: single-frame in the open loop, consecutive-frame "
        "in the closed loop), scenes with at least one event out of all scenes, with 95 % bootstrap CIs "
        "over nuScenes scenes; for an attacked run, the paired change from benign [CI]. Paper: attacked, "
        "AgentFormer, 150 nuScenes validation scenes.",
        "",
        "Frames (from the current frame c): "
        + "; ".join(
            f"{loop} loop c{lo:+d} .. c{hi:+d}" for loop, (lo, hi) in result.get("frames", {}).items()
        )
        + ". The two loops cover different frames: their counts are not comparable with each other.",
        "",
        f"| | {head} |",
        "|---|" + "---:|" * len(cols),
    ]

    intervals = result.get("intervals", {})

    def cell(loop: str, p: str, metric: str) -> str:
        names = plan_rows[loop]
        parts = []
        for name in names:
            key = run_key(p, loop, name)
            r = runs.get(key)
            if r is not None:
                text = f"{r[metric]}/{r['scenes']}"
                ci = intervals.get(key, {}).get(metric)
                if ci is not None:
                    text += f" [{ci['lo']:.0f}, {ci['hi']:.0f}]"
                    if "change" in ci:
                        c = ci["change"]
                        text += f" (Δ {c['value']:+d} [{c['lo']:+.0f}, {c['hi']:+.0f}])"
                parts.append(text + ("" if name == "none" else f" ({name})"))
        return " -> ".join(parts)

    for label, metric in (
        ("**At-fault collisions** (nuPlan's classification)", "at_fault"),
        ("  of them with the adversarial agent", "at_fault_adv"),
        ("Collisions, all", "collisions"),
        ("  of them with the adversarial agent", "collisions_adv"),
        ("  of them rear-ended (the replayed agent from behind)", "collisions_rear"),
        ("Off road", "offroad"),
        ("Hard braking (< -4 m/s^2)", "hard_brake"),
    ):
        lines.append(f"| {label} | " + " | ".join(cell(loop, p, metric) for loop, p in cols) + " |")
    paper_c = [f"{PAPER[(p, loop)][0]}/150" if (p, loop) in PAPER else "–" for loop, p in cols]
    paper_o = [
        f"{PAPER[(p, loop)][1]}/150" if (p, loop) in PAPER and p != "rule_based" else "–" for loop, p in cols
    ]
    lines.append("| Paper: collisions (attacked) | " + " | ".join(paper_c) + " |")
    lines.append("| Paper: off road (attacked) | " + " | ".join(paper_o) + " |")
    secs = result["seconds"]
    lines += ["", "Wall time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in secs.items())]
    return "\n".join(lines) + "\n"


@hydra.main(version_base="1.3", config_path="../conf", config_name="planning")
def main(cfg: DictConfig) -> None:
    with exit_on_checkpoint_error():  # one line naming the file, no traceback
        evaluate(cfg)


if __name__ == "__main__":
    main()
