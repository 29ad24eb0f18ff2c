"""Off-road rates split by the scored agents' current speed: a checkpoint vs constant velocity vs truth.

python -m benchmarks.offroad_by_speed <ckpt> [--data nuscenes] [--split val] [--max-batches N]
                                      [--bins 0 0.5 2 5] [--out FILE]

Answers "where do a model's off-road predictions come from": ORR_K (share of the K sampled trajectories
with any point off the drivable raster, the nuScenes devkit's definition) and ORR_steps_K (share of
predicted points off-road, the AdvDO code's) per speed bin, for the checkpoint's predictor, the
constant-velocity baseline and the ground-truth future, over the same scored agents (those whose last
two history frames are observed, so that the current speed is defined). Prints JSON.
"""

from __future__ import annotations

import argparse
import itertools
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from benchmarks.report import emit_json
from data.batch import SceneBatch
from data.datamodule import datamodule_from_config
from models.checkpoint import exit_on_checkpoint_error
from models.constant_velocity import ConstantVelocity
from trainers.metrics import per_agent_offroad
from trainers.module import load_predictor

CONF = Path(__file__).resolve().parents[1] / "conf"


def current_speed(batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Speed [B, N] from the last two history frames (m/s) and where it is defined (scored agents)."""
    speed = (batch.hist[:, :, -1] - batch.hist[:, :, -2]).norm(dim=-1) / batch.dt
    return speed, batch.pred_mask & batch.hist_mask[:, :, -1] & batch.hist_mask[:, :, -2]


def offroad_by_speed(
    predictors: Mapping[str, Callable], batches: Iterable[SceneBatch], k: int, bins: list[float]
) -> dict:
    """Per speed bin (lower edges `bins`, m/s) and in all: agents, and ORR_k / ORR_steps_k of each
    predictor's K samples and of the ground-truth future, over the scored agents with a current speed."""
    edges = torch.tensor([*bins, float("inf")])
    names = [*predictors, "ground_truth"]
    sums = {name: torch.zeros(len(bins), 2) for name in names}  # (ORR, ORR_steps) summed per bin
    counts = torch.zeros(len(bins))
    with torch.no_grad():
        for i, batch in enumerate(batches):
            speed, valid = current_speed(batch)
            bin_of = torch.bucketize(speed, edges[1:-1], right=True)  # [B, N]
            onehot = torch.nn.functional.one_hot(bin_of, len(bins)).float() * valid[..., None]
            counts += onehot.sum((0, 1))
            torch.manual_seed(i)
            samples = {name: p(batch, num_samples=k).samples for name, p in predictors.items()}
            samples["ground_truth"] = batch.fut[:, :, None]
            for name, s in samples.items():
                off = per_agent_offroad(s, batch)
                rates = torch.stack([off["ORR"], off["ORR_steps"]], dim=-1)  # [B, N, 2]
                sums[name] += torch.einsum("bnj,bnr->jr", onehot, rates)

    def rates(total: torch.Tensor, n: torch.Tensor) -> dict[str, float]:
        orr, steps = (total / n.clamp(min=1)).tolist()
        return {f"ORR_{k}": orr, f"ORR_steps_{k}": steps}

    rows = []
    for j, low in enumerate(bins):
        high = bins[j + 1] if j + 1 < len(bins) else None  # None: no upper edge
        row = {"speed_min": low, "speed_max": high, "agents": int(counts[j])}
        for name in names:
            row.update({f"{name}/{key}": v for key, v in rates(sums[name][j], counts[j]).items()})
        rows.append(row)
    total = {"agents": int(counts.sum())}
    for name in names:
        total.update({f"{name}/{key}": v for key, v in rates(sums[name].sum(0), counts.sum()).items()})
    return {"bins": rows, "all": total}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ckpt", type=Path, help="a train.py checkpoint (TrajectoryModule)")
    parser.add_argument("--data", default="nuscenes", help="a conf/data option with maps")
    parser.add_argument("--split", default="val")
    parser.add_argument("--max-batches", type=int, default=None)
    parser.add_argument(
        "--bins", type=float, nargs="+", default=[0.0, 0.5, 2.0, 5.0], help="bin lower edges, m/s"
    )
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = parser.parse_args()

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"data={args.data}", f"data.test_split={args.split}"])
    if not cfg.data.has_maps:
        raise ValueError(f"data={args.data} has no maps: off-road rates need data.has_maps=true")
    with exit_on_checkpoint_error():
        predictor, _ = load_predictor(args.ckpt, key="ckpt")
    predictor.eval()
    k = cfg.data.num_samples
    predictors = {"model": predictor, "constant_velocity": ConstantVelocity(cfg.data.fut_len, k)}
    dm = datamodule_from_config(cfg.data, cfg.paths.cache_dir)
    dm.setup("test")
    batches = itertools.islice(dm.test_dataloader(), args.max_batches)
    result = {
        "ckpt": str(args.ckpt),
        "data": args.data,
        "split": args.split,
        **offroad_by_speed(predictors, batches, k, args.bins),
    }
    emit_json(result, args.out)


if __name__ == "__main__":
    main()
