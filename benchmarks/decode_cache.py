"""AgentFormer autoregressive decoding with and without the KV cache, in one run; prints JSON.

python -m benchmarks.decode_cache [--preset full|small] [--batch 32] [--agents 6] [--samples 5]

Times `AgentFormer.decode` alone (eval: no grad; train mode: decoder forward + backward) on one fixed
context and the same latents,
and reports the largest difference between the two decodings (they are equal up to float rounding).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from benchmarks.report import cpu_model
from models.agentformer import AgentFormer
from tests.factories import make_batch

PRESETS = {
    "full": dict(d_model=256, ff_dim=512, nhead=8, num_layers=2, dec_mlp=[512, 256]),
    "small": dict(d_model=64, ff_dim=128, nhead=4, num_layers=1, dec_mlp=[128, 64]),
}


def timed_pair(uncached, cached, repeats: int) -> tuple[float, float]:
    """Best-of-`repeats` seconds of each, interleaved so that load from other processes hits both alike."""
    best = [float("inf"), float("inf")]
    uncached(), cached()  # warm-up
    for _ in range(repeats):
        for i, fn in enumerate((uncached, cached)):
            start = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - start)
    return best[0], best[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="full")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--agents", type=int, default=6)
    parser.add_argument("--samples", type=int, default=5)
    parser.add_argument("--fut-len", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()

    torch.manual_seed(0)
    model = AgentFormer(use_map=True, fut_len=args.fut_len, **PRESETS[args.preset]).to(args.device)
    batch = make_batch(args.batch, num_agents=args.agents, fut_len=args.fut_len, agents_per_scene=None).to(
        args.device
    )
    z = torch.randn(args.batch, batch.num_agents, args.samples, model.z_dim, device=args.device)
    result = {
        "benchmark": "agentformer_decode_cache",
        "preset": args.preset,
        "parameters": sum(p.numel() for p in model.parameters()),
        "batch_scenes": args.batch,
        "agents_per_scene_max": batch.num_agents,
        "samples": args.samples,
        "fut_len": args.fut_len,
        "device": args.device if args.device != "cpu" else f"cpu ({cpu_model()})",
        "torch_threads": torch.get_num_threads(),
        "repeats": args.repeats,
    }

    model.eval()
    with torch.no_grad():
        ctx = model.context(batch)
        diff = (model.decode(ctx, z, cache=True) - model.decode(ctx, z, cache=False)).abs().max().item()
        sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
        result["eval_uncached_s"], result["eval_cached_s"] = timed_pair(
            lambda: (model.decode(ctx, z, cache=False), sync()),
            lambda: (model.decode(ctx, z, cache=True), sync()),
            args.repeats,
        )
    result["eval_max_abs_diff_m"] = diff * model.traj_scale
    result["eval_speedup"] = result["eval_uncached_s"] / result["eval_cached_s"]

    model.train()
    with torch.no_grad():
        ctx = model.context(batch)  # encoders and map CNN are outside the timing

    def train_step(cache: bool) -> None:
        out = model.decode(ctx, z, cache=cache)
        out.square().mean().backward()
        model.zero_grad(set_to_none=True)
        sync()

    result["train_uncached_s"], result["train_cached_s"] = timed_pair(
        lambda: train_step(False), lambda: train_step(True), args.repeats
    )
    result["train_speedup"] = result["train_uncached_s"] / result["train_cached_s"]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
