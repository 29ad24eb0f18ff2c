"""Training / attack / evaluation throughput, two comparisons in one run each; JSON on stdout.

python -m benchmarks.train_throughput batching [--preset small|full] [--batch 32] [--steps 2] [--no-map]
    AgentFormer training steps on B scenes at once vs one scene at a time (the original's way), the same B
    synthetic scenes (tests.factories.make_batch, 3-6 vehicles each, maps on).
python -m benchmarks.train_throughput settings [--model agentformer|trajectron] [--batch 32] [--repeats 3]
        [--settings eager compile bf16 compile_bf16] [--workloads train attack eval]
    The same model, weights and batch under each setting: `compile` = torch.compile (inductor),
    `bf16` = torch.autocast(bfloat16); per workload the seconds of one call (best of `--repeats`, the
    settings interleaved so that load from other processes hits all alike), the speed-up over eager, the
    one-off compile time, and how far the result is from eager's under the same seed: `train` = loss and
    backward (relative difference of the loss), `attack` = the gradient of the best-of-K ADE objective
    with respect to the history, in eval mode, as an attack's PGD step computes it (relative L2
    difference), `eval` = K samples without gradients (max abs difference, m).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections.abc import Callable

import torch
from torch import Tensor, nn

from benchmarks.decode_cache import PRESETS
from benchmarks.report import cpu_model
from data.batch import SceneBatch
from models.agentformer import AgentFormer
from models.trajectron import Trajectron
from tests.factories import make_batch

SETTINGS = ("eager", "compile", "bf16", "compile_bf16")
WORKLOADS = ("train", "attack", "eval")


def one_scene(batch: SceneBatch, b: int) -> SceneBatch:
    """Scene b alone, its padding agents removed."""
    s = batch.index([b])
    n = int(s.agent_mask.sum())
    per_agent = ("hist", "hist_mask", "fut", "fut_mask", "agent_mask", "pred_mask", "heading", "agent_type")
    return s.replace(**{k: getattr(s, k)[:, :n] for k in per_agent})


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(device)
    return f"cpu ({cpu_model()}, {torch.get_num_threads()} threads)"


def batching(args: argparse.Namespace) -> dict:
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
    return {
        "benchmark": "agentformer_train_throughput",
        "preset": args.preset,
        "parameters": sum(p.numel() for p in model.parameters()),
        "use_map": args.map,
        "num_samples": model.default_num_samples,
        "batch_scenes": args.batch,
        "agents_per_scene": f"{min(counts)}-{max(counts)}",
        "device": device_name(args.device),
        "steps": args.steps,
        "batched_samples_per_s": batched,
        "one_scene_samples_per_s": single,
        "speedup": batched / single,
    }


def build_model(name: str) -> nn.Module:
    torch.manual_seed(0)
    if name == "agentformer":
        return AgentFormer(use_map=True, **PRESETS["small"])
    return Trajectron(fut_len=12, num_samples=5, use_map=True, node_types=["VEHICLE"])


def workload(model: nn.Module, batch: SceneBatch, name: str) -> Callable[[], Tensor]:
    """One call of a workload; returns the tensor that is compared across settings."""

    def train() -> Tensor:
        model.train()
        model.zero_grad(set_to_none=True)
        loss = model.loss(batch)["loss"]
        loss.backward()
        return loss.detach().float()

    def attack() -> Tensor:
        model.eval()
        hist = batch.hist.clone().requires_grad_(True)
        samples = model(batch.replace(hist=hist)).samples  # [B, N, K, T, 2]
        ade = (samples - batch.fut[:, :, None]).norm(dim=-1).mean(-1).amin(-1)  # [B, N]
        (grad,) = torch.autograd.grad((ade * batch.pred_mask).sum(), hist)
        return grad.float()

    def evaluate() -> Tensor:
        model.eval()
        with torch.no_grad():
            return model(batch).samples.float()

    return {"train": train, "attack": attack, "eval": evaluate}[name]


def difference(name: str, value: Tensor, reference: Tensor) -> float:
    if name == "eval":
        return float((value - reference).abs().max())
    return float((value - reference).norm() / reference.norm().clamp_min(1e-12))


def settings(args: argparse.Namespace) -> dict:
    # compiled random ops draw exactly what eager draws, so results can be compared under one seed
    torch._inductor.config.fallback_random = True
    model = build_model(args.model).to(args.device)
    counts = [3 + (b % 4) for b in range(args.batch)]
    batch = make_batch(args.batch, agents_per_scene=counts, with_maps=True).to(args.device)
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    device_type = "cuda" if args.device.startswith("cuda") else "cpu"
    results: dict[str, dict] = {}
    for name in args.workloads:
        eager = workload(model, batch, name)
        fns = {}
        for setting in args.settings:
            fn = torch.compile(eager) if setting.startswith("compile") else eager
            autocast = torch.autocast(device_type, dtype=torch.bfloat16) if setting.endswith("bf16") else None
            fns[setting] = (fn, autocast)

        def call(setting: str, fns: dict = fns) -> Tensor:
            fn, autocast = fns[setting]
            torch.manual_seed(0)
            with autocast if autocast is not None else contextlib.nullcontext():
                out = fn()
            sync()
            return out

        first, outputs = {}, {}
        for setting in args.settings:  # warm-up, compiling where asked
            start = time.perf_counter()
            outputs[setting] = call(setting)
            first[setting] = time.perf_counter() - start
        best = dict.fromkeys(args.settings, float("inf"))
        for _ in range(args.repeats):
            for setting in args.settings:
                start = time.perf_counter()
                call(setting)
                best[setting] = min(best[setting], time.perf_counter() - start)
        reference = outputs.get("eager")
        results[name] = {
            setting: {
                "seconds": best[setting],
                "speedup_vs_eager": best["eager"] / best[setting] if "eager" in best else None,
                "first_call_seconds": first[setting],
                "difference_vs_eager": (
                    difference(name, outputs[setting], reference) if reference is not None else None
                ),
            }
            for setting in args.settings
        }
    return {
        "benchmark": "settings_throughput",
        "model": args.model,
        "parameters": sum(p.numel() for p in model.parameters()),
        "batch_scenes": args.batch,
        "agents_per_scene": f"{min(counts)}-{max(counts)}",
        "device": device_name(args.device),
        "torch": torch.__version__,
        "repeats": args.repeats,
        "difference": {
            "train": "relative difference of the loss",
            "attack": "relative L2 difference of d objective / d history",
            "eval": "max abs difference of the samples (m)",
        },
        "workloads": results,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="compare", required=True)
    b = sub.add_parser("batching", help="B scenes per step vs one scene per step (AgentFormer training)")
    b.add_argument("--preset", choices=sorted(PRESETS), default="small")
    b.add_argument("--batch", type=int, default=32)
    b.add_argument("--steps", type=int, default=2, help="timed passes over the B scenes per regime")
    b.add_argument("--map", action=argparse.BooleanOptionalAction, default=True, help="the map branch")
    s = sub.add_parser("settings", help="eager vs torch.compile vs bf16 autocast, one model")
    s.add_argument("--model", choices=("agentformer", "trajectron"), default="agentformer")
    s.add_argument("--batch", type=int, default=32)
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--settings", nargs="+", choices=SETTINGS, default=list(SETTINGS))
    s.add_argument("--workloads", nargs="+", choices=WORKLOADS, default=list(WORKLOADS))
    for p in (b, s):
        p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    if args.compare == "settings" and "eager" not in args.settings:
        parser.error("--settings must include eager (the reference of the speed-ups and differences)")
    print(json.dumps(batching(args) if args.compare == "batching" else settings(args), indent=2))


if __name__ == "__main__":
    main()
