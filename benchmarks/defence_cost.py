"""Inference cost of the test-time defences vs the plain predictor, side by side in one run; JSON out.

python -m benchmarks.defence_cost [--model lstm] [--scenes 32] [--copies 20] [--repeats 5] [--out FILE]

The predictor is a conf/model option built untrained (its cost does not depend on the weights), on
--scenes generated scenes (the built-in generator with maps, `models.conformance.conformance_batch`).
Timed under no_grad, interleaved, best of --repeats after a warm-up: the plain predictor,
`RandomizedSmoothing` with --copies copies (noise=positions and noise=controls; one batched call of
copies x scenes) and `TrajectorySmoothing`. Reported per setting: seconds per call and per scene, and the
ratio to the plain predictor (randomized smoothing's floor is about --copies: the model runs on that many
times the scenes).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from benchmarks.report import cpu_model, emit_json
from models.checkpoint import instantiate_predictor
from models.conformance import conformance_batch
from models.defence import RandomizedSmoothing, TrajectorySmoothing

CONF = Path(__file__).resolve().parents[1] / "conf"


def best_times(calls: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Best-of-`repeats` seconds of each call, interleaved so that load from other processes hits all."""
    best = dict.fromkeys(calls, float("inf"))
    for fn in calls.values():  # warm-up
        fn()
    for _ in range(repeats):
        for name, fn in calls.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="lstm", help="a conf/model option")
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--copies", type=int, default=20)
    parser.add_argument("--sigma", type=float, default=0.25)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="eval", overrides=[f"model={args.model}"])
    plain = instantiate_predictor(cfg.model).eval()
    batch = conformance_batch(cfg.data.hist_len, cfg.data.fut_len, cfg.data.dt, num_scenes=args.scenes)
    models = {
        "plain": plain,
        "randomized_smoothing_positions": RandomizedSmoothing(plain, args.sigma, args.copies, "positions"),
        "randomized_smoothing_controls": RandomizedSmoothing(plain, args.sigma, args.copies, "controls"),
        "trajectory_smoothing": TrajectorySmoothing(plain),
    }
    with torch.no_grad():
        seconds = best_times({name: (lambda m=m: m(batch)) for name, m in models.items()}, args.repeats)
    result = {
        "benchmark": "defence_cost",
        "model": f"{cfg.model._target_} ({args.model}, untrained)",
        "data": "generator (models.conformance.conformance_batch, with maps)",
        "scenes": batch.batch_size,
        "agents_per_scene_max": batch.num_agents,
        "samples": plain.default_num_samples,
        "copies": args.copies,
        "sigma": args.sigma,
        "repeats": args.repeats,
        "threads": torch.get_num_threads(),
        "machine": cpu_model(),
        "torch": torch.__version__,
    }
    for name, s in seconds.items():
        result[f"{name}_s"] = s
        result[f"{name}_s_per_scene"] = s / batch.batch_size
        if name != "plain":
            result[f"{name}_over_plain"] = s / seconds["plain"]
    emit_json(result, args.out)


if __name__ == "__main__":
    main()
