"""Attack throughput: scenes/s with B scenes per call vs one scene per call, same model, one run, JSON out.

Paper settings: AdvDO Opt-init, 30 PGD steps, f = 5, 5 reconstruction steps. The victim is the LSTM
baseline (untrained weights: throughput does not depend on them) on generated nuScenes-like scenes
(tests.factories.make_batch: H = 4, T = 12, dt = 0.5 s).

    python -m benchmarks.attack_throughput --scenes 64 --agents 6 --out attack_throughput.json

The LSTM samples its latent per forward, so batched and single-scene results differ in their random
draws; tests/test_attacks.py checks batched == per scene on a deterministic model.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from advdo.advdo import AdvDO
from benchmarks.report import cpu_model
from models.lstm import LSTMPredictor
from tests.factories import make_batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=64, help="scenes in the batched call (B)")
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="attack_throughput.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = LSTMPredictor(hist_len=4, fut_len=12, num_samples=5)
    batch = make_batch(args.scenes, args.agents, 4, 12, with_maps=False, seed=0)
    attack = AdvDO(mode="opt_init", steps=args.steps, factor=5)
    attack(model, batch.index(slice(0, 2)))  # warm-up

    start = time.perf_counter()
    attack(model, batch)
    t_batched = time.perf_counter() - start

    start = time.perf_counter()
    for b in range(args.scenes):
        attack(model, batch.index(slice(b, b + 1)))
    t_single = time.perf_counter() - start

    result = {
        "attack": "AdvDO opt_init",
        "pgd_steps": args.steps,
        "factor": 5,
        "model": "LSTMPredictor(hidden=64, K=5)",
        "scenes": args.scenes,
        "agents_per_scene": args.agents,
        "threads": args.threads,
        "batched_seconds": t_batched,
        "single_seconds": t_single,
        "batched_scenes_per_s": args.scenes / t_batched,
        "single_scenes_per_s": args.scenes / t_single,
        "speedup": t_single / t_batched,
        "torch": torch.__version__,
        "machine": cpu_model(),
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
