"""AgentFormer training throughput: B scenes per step vs one scene per step, same model, one run; JSON.

python -m benchmarks.train_throughput [--preset small|full] [--batch 32] [--steps 2] [--no-map]

Both regimes run full training steps (stage-1 loss with K prior samples + the posterior sample, backward,
Adam step) on the same B synthetic scenes (tests.factories.make_batch, 3-6 vehicles each, maps on). The
one-scene regime feeds each scene alone without padding, as the original implementation does.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from benchmarks.decode_cache import PRESETS
from data.batch import SceneBatch
from models.agentformer import AgentFormer
from tests.factories import make_batch


def one_scene(batch: SceneBatch, b: int) -> SceneBatch:
    """Scene b alone, its padding agents removed."""
    s = batch.index([b])
    n = int(s.agent_mask.sum())
    per_agent = ("hist", "hist_mask", "fut", "fut_mask", "agent_mask", "pred_mask", "heading", "agent_type")
    return s.replace(**{k: getattr(s, k)[:, :n] for k in per_agent})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--steps", type=int, default=2, help="timed passes over the B scenes per regime")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument(
        "--map", action=argparse.BooleanOptionalAction, default=True, help="the map branch (nuScenes w/ map)"
    )
    args = parser.parse_args()

    torch.manual_seed(0)
    model = AgentFormer(use_map=args.map, **PRESETS[args.preset]).to(args.device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    counts = [3 + (b % 4) for b in range(args.batch)]
    batch = make_batch(args.batch, agents_per_scene=counts, with_maps=args.map).to(args.device)
    scenes = [one_scene(batch, b) for b in range(args.batch)]
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)

    def step(b: SceneBatch) -> None:
        opt.zero_grad(set_to_none=True)
        model.loss(b)["loss"].backward()
        opt.step()

    def run(batched: bool) -> float:
        step(batch if batched else scenes[0])  # warm-up
        sync()
        start = time.perf_counter()
        for _ in range(args.steps):
            for b in [batch] if batched else scenes:
                step(b)
        sync()
        return args.steps * args.batch / (time.perf_counter() - start)

    batched = run(True)
    single = run(False)
    print(
        json.dumps(
            {
                "benchmark": "agentformer_train_throughput",
                "preset": args.preset,
                "parameters": sum(p.numel() for p in model.parameters()),
                "use_map": args.map,
                "num_samples": model.default_num_samples,
                "batch_scenes": args.batch,
                "agents_per_scene": f"{min(counts)}-{max(counts)}",
                "device": args.device if args.device != "cpu" else f"cpu ({platform.machine()})",
                "torch_threads": torch.get_num_threads(),
                "steps": args.steps,
                "batched_samples_per_s": batched,
                "one_scene_samples_per_s": single,
                "speedup": batched / single,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
