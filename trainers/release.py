"""Released predictors (`pretrained/`): predictor weights + model config, a few MB, with the command that
made them.

    python -m trainers.release <run>/checkpoints/<best>.ckpt pretrained/<name>.ckpt \
        --command "python train.py experiment=..." --notes "best: epoch 3" --metric val/minADE_5=2.36 [...]

A release keeps only what evaluation needs from a TrajectoryModule checkpoint: `state_dict` with the
`predictor.*` weights (float32) and `hyper_parameters.model_config`, plus `release`: the format, the
command, free-text `notes` (how the run went: stopped early, resumed, which epoch was best), the source
checkpoint's name and epoch, the metrics it is released with (`--metric`: the val score, test scores),
and the code commit (`git rev-parse HEAD`, `dirty` when the work tree had uncommitted changes). It has the
checkpoint layout, so `trainers.module.load_predictor` and `python eval.py ckpt_path=pretrained/<name>.ckpt`
take it as they take a training checkpoint; it holds only tensors and plain data, as every checkpoint
must (`models.checkpoint` loads with weights_only=True). A DLow model's config names its stage-1
checkpoint (`predictor_ckpt`), a file of someone's run dir: the release replaces it with the stage-1
architecture, whose weights are in the release's own state dict.

The file's sha256 cannot be inside it: the release writes it into `SHA256SUMS` beside the file (the
`sha256sum -c` format, one line per release; `tests/test_pretrained.py` checks every release against it)
and prints it for the table of pretrained/README.md.
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
from pathlib import Path
from typing import Any

import torch

from advdo.atomic import atomic_path
from models.checkpoint import CheckpointError, load_checkpoint, predictor_state, stored_model_config

# 2: `notes` and `commit` / `dirty` (1: the command held the notes, no commit)
RELEASE_FORMAT = "advdo-release/2"
SUMS = "SHA256SUMS"
REPO = Path(__file__).resolve().parents[1]


def portable_model_config(model_config: dict[str, Any]) -> dict[str, Any]:
    """The model config without references to other checkpoint files (DLow's stage-1 path)."""
    config = dict(model_config)
    if config.get("predictor_ckpt"):
        from models.dlow import stage1_architecture

        if config.get("predictor") is None:
            config["predictor"] = stage1_architecture(config["predictor_ckpt"])
        config["predictor_ckpt"] = None
    return config


def code_commit() -> tuple[str | None, bool]:
    """(`git rev-parse HEAD` of this repository, whether tracked files have uncommitted changes); (None,
    False) outside a git checkout."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        )
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None, False
    return head.stdout.strip(), bool(status.stdout.strip())


def sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_sums(path: str | Path) -> dict[str, str]:
    """file name -> sha256 of a SHA256SUMS file (`<hex>  <name>` lines)."""
    sums = {}
    for line in Path(path).read_text().splitlines():
        if line.strip():
            digest, name = line.split(maxsplit=1)
            sums[name.lstrip("*")] = digest
    return sums


def record_sum(out_path: Path) -> str:
    """Add or replace the line of `out_path` in the SHA256SUMS beside it; returns the sha256."""
    sums_path = out_path.parent / SUMS
    sums = read_sums(sums_path) if sums_path.is_file() else {}
    sums[out_path.name] = sha256(out_path)
    sums_path.write_text("".join(f"{d}  {n}\n" for n, d in sorted(sums.items())))
    return sums[out_path.name]


def release(
    ckpt_path: str | Path,
    out_path: str | Path,
    command: str,
    metrics: dict[str, float],
    notes: str = "",
    commit: tuple[str | None, bool] | None = None,
) -> Path:
    """Write the release of a TrajectoryModule checkpoint to `out_path` and its sha256 to SHA256SUMS
    (module docstring); `commit` (hash, dirty) defaults to this checkout's."""
    ckpt = load_checkpoint(
        ckpt_path, key="ckpt", expected="a TrajectoryModule checkpoint written by train.py"
    )
    config = stored_model_config(ckpt, ckpt_path, "ckpt", hint="not a TrajectoryModule checkpoint")
    state = {
        f"predictor.{k}": v.float() if v.is_floating_point() else v
        for k, v in predictor_state(ckpt, ckpt_path, "ckpt").items()
    }
    head, dirty = commit if commit is not None else code_commit()
    out = {
        "state_dict": state,
        "hyper_parameters": {"model_config": portable_model_config(config)},
        "release": {
            "format": RELEASE_FORMAT,
            "command": command,
            "notes": notes,
            "epoch": ckpt.get("epoch"),
            "source": Path(ckpt_path).name,
            "metrics": dict(metrics),
            "commit": head,
            "dirty": dirty,
        },
    }
    out_path = Path(out_path)
    with atomic_path(out_path) as tmp:  # creates the folder too
        torch.save(out, tmp)
    record_sum(out_path)
    return out_path


def _metric(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"--metric wants NAME=VALUE, got {text!r}")
    return name, float(value)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("ckpt", help="TrajectoryModule checkpoint")
    parser.add_argument("out", help="release file, e.g. pretrained/<name>.ckpt")
    parser.add_argument("--command", required=True, help="the command that trained the checkpoint")
    parser.add_argument("--notes", default="", help="free text: stopped early, resumed, best epoch, ...")
    parser.add_argument("--metric", type=_metric, action="append", default=[], help="NAME=VALUE, repeatable")
    args = parser.parse_args()
    commit = code_commit()
    try:
        path = release(args.ckpt, args.out, args.command, dict(args.metric), args.notes, commit)
    except CheckpointError as err:
        raise SystemExit(f"error: {err}") from None
    if commit[1]:
        print(f"warning: released from {commit[0]} with uncommitted changes (release.dirty)")
    print(f"{path}: {path.stat().st_size / 1e6:.2f} MB, sha256 {sha256(path)} (in {path.parent / SUMS})")


if __name__ == "__main__":
    main()
