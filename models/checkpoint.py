"""The one checkpoint loader: every checkpoint file (training checkpoints, `pretrained/` releases, DLow's
stage-1 file, Lightning's resume) is read by `load_checkpoint`, safely and with named errors.

Safe: `torch.load(..., weights_only=True)`, which builds only tensors and plain containers (dict, list,
str, numbers, None) and refuses any other global a pickle names, so a checkpoint cannot run code when it
is loaded. Our checkpoints need nothing more (`SAFE_GLOBALS` is empty): `TrajectoryModule` stores its
hyperparameters as plain containers (the model config via `OmegaConf.to_container`), Lightning's loop,
callback, optimiser and scheduler states are plain too. A checkpoint's stored model config is code in
another form (Hydra's `_target_` imports and calls what it names), so `check_model_config` accepts only a
`_target_` that is a Predictor class (of `models/`, or your own: docs/own_predictor.md), with no nested
`_target_`, before anything is built from it. (Naming a class imports its module, code already installed
here; nothing that is not a Predictor class is ever called.)

Errors: `CheckpointError` (a ValueError), one line naming the file, the config key it came from
(`ckpt_path`, `init_ckpt`, `model.predictor_ckpt`, `--ckpts`, ...) and what was expected; a missing file
is a `CheckpointNotFoundError` (also a FileNotFoundError). Entry points print that line and exit 1
(`exit_on_checkpoint_error`) instead of a traceback through torch or pickle.
"""

from __future__ import annotations

import contextlib
import importlib
import pickle
import re
import warnings
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

# extra globals a safe load may build (torch.serialization.safe_globals): none are needed, see above
SAFE_GLOBALS: tuple = ()
EXPECTED = "a checkpoint written by train.py (<run>/checkpoints/*.ckpt) or a release in pretrained/"
_TARGET = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: one line, `<key>='<path>': <problem>; expected <what>`."""

    def __init__(self, path: str | Path, key: str | None, problem: str, expected: str | None = None) -> None:
        self.path, self.key, self.problem, self.expected = str(path), key, problem, expected
        # a config key or flag reads `key='path'`; a description (with spaces) reads `'path' (description)`
        where = (
            repr(self.path) if not key else f"{self.path!r} ({key})" if " " in key else f"{key}={self.path!r}"
        )
        message = f"{where}: {problem}" + (f"; expected {expected}" if expected else "")
        super().__init__(" ".join(message.split()))  # one line

    def __reduce__(self):  # picklable (multiprocessing) despite the constructor's arguments
        return (type(self), (self.path, self.key, self.problem, self.expected))


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist."""


def last_checkpoint(run_dir: str | Path) -> Path:
    """Where a train.py run keeps the checkpoint to resume from: `conf/callbacks/default.yaml`'s
    `last_checkpoint` callback writes it after every epoch (`ckpt_path=<run>/checkpoints/last.ckpt`)."""
    return Path(run_dir) / "checkpoints" / "last.ckpt"


def load_checkpoint(
    path: str | Path, key: str | None = "ckpt_path", map_location: Any = "cpu", expected: str = EXPECTED
) -> dict[str, Any]:
    """The checkpoint dict at `path`, loaded with `weights_only=True`; CheckpointError (naming `key`) for a
    missing file, a file that is not a PyTorch checkpoint, or one that needs more than plain data."""
    path = Path(path)
    if not path.exists():
        raise CheckpointNotFoundError(path, key, "no such file", expected)
    if not path.is_file():
        raise CheckpointError(path, key, "is not a file", expected)
    try:
        with torch.serialization.safe_globals(list(SAFE_GLOBALS)), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol")  # raw pickles: refused
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        if found is not None:
            raise CheckpointError(
                path,
                key,
                f"refused: loading it would import and call {found.group(1)} (a pickle that can run code or "
                "build objects; only tensors and plain containers are loaded)",
                expected + ", holding only tensors and plain data",
            ) from None
        raise CheckpointError(path, key, f"not a PyTorch checkpoint ({_describe(path)})", expected) from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile):
        problem = f"not a readable PyTorch checkpoint ({_describe(path)})"
        raise CheckpointError(path, key, problem, expected) from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(path, key, f"holds a {type(ckpt).__name__}, not a checkpoint dict", expected)
    return ckpt


def _describe(path: Path) -> str:
    """What the file looks like instead of a checkpoint (for the error line)."""
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(64)
    if size == 0:
        return "an empty file"
    if head.startswith(b"PK"):
        return f"a damaged or truncated zip archive of {size} bytes"
    text = head.decode("utf-8", errors="replace")
    body = text.rstrip("\ufffd")  # without a character that the 64th byte cut
    if "\ufffd" in body or not all(c.isprintable() or c in "\t\r\n" for c in body):
        return f"{size} bytes of binary data"
    kind = "JSON" if text.lstrip()[:1] in ("{", "[") else "text"
    return f"a {kind} file of {size} bytes starting {text[:20]!r}"


def state_dict_of(
    ckpt: Mapping[str, Any], path: str | Path, key: str | None, expected: str = EXPECTED
) -> dict:
    """The checkpoint's `state_dict`, or the checkpoint itself when it is a bare state dict of tensors."""
    state = ckpt.get("state_dict", ckpt)
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise CheckpointError(path, key, "has no state_dict of tensors", expected)
    return dict(state)


def predictor_state(
    ckpt: Mapping[str, Any], path: str | Path, key: str | None, expected: str = EXPECTED
) -> dict[str, Tensor]:
    """The `predictor.<name>` weights of a TrajectoryModule checkpoint, prefix stripped."""
    state = state_dict_of(ckpt, path, key, expected)
    out = {k[len("predictor.") :]: v for k, v in state.items() if k.startswith("predictor.")}
    if not out:
        raise CheckpointError(path, key, "holds no 'predictor.*' weights", expected)
    return out


def stored_model_config(
    ckpt: Mapping[str, Any],
    path: str | Path,
    key: str | None,
    hint: str = "set model=... to the model it holds",
) -> dict[str, Any]:
    """The model config a TrajectoryModule checkpoint stores (`hyper_parameters.model_config`), checked."""
    hparams = ckpt.get("hyper_parameters")
    config = hparams.get("model_config") if isinstance(hparams, Mapping) else None
    if config is None:
        raise CheckpointError(
            path, key, f"stores no model config (hyper_parameters.model_config); {hint}", EXPECTED
        )
    return check_model_config(config, path, key)


def check_model_config(config: Any, path: str | Path, key: str | None) -> dict[str, Any]:
    """A stored model config that is safe to instantiate: a dict whose `_target_` is a Predictor class
    (`models.*` or your own), with no `_target_` below it (Hydra would import and call whatever it names)."""
    from models.base import Predictor

    if not isinstance(config, Mapping):
        raise CheckpointError(
            path, key, f"its model config is a {type(config).__name__}, not a mapping", EXPECTED
        )
    target = config.get("_target_")
    if not (isinstance(target, str) and _TARGET.fullmatch(target)):
        raise CheckpointError(
            path, key, f"its model config names {target!r}, not a Predictor class", EXPECTED
        )
    module, _, name = target.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name, None)
    except Exception as err:  # any failure to import it: a bad checkpoint here
        raise CheckpointError(
            path, key, f"its model config names {target!r}, whose module does not import ({err!r})", EXPECTED
        ) from None
    if not (isinstance(cls, type) and issubclass(cls, Predictor)):
        raise CheckpointError(
            path, key, f"its model config names {target!r}, not a Predictor class", EXPECTED
        )
    nested = [k for k, v in config.items() if k != "_target_" and _has_target(v)]
    if nested:
        raise CheckpointError(
            path, key, f"its model config has objects to build under {nested} (nested _target_)", EXPECTED
        )
    return dict(config)


def _has_target(value: Any) -> bool:
    if isinstance(value, Mapping):
        return "_target_" in value or any(_has_target(v) for v in value.values())
    if isinstance(value, list | tuple):
        return any(_has_target(v) for v in value)
    return False


def instantiate_predictor(config: Any) -> nn.Module:
    """`hydra.utils.instantiate(config)`, with a CheckpointError raised while building (DLow's
    `predictor_ckpt`) re-raised as itself instead of inside Hydra's multi-line InstantiationException."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        return instantiate(config)
    except InstantiationException as err:
        if isinstance(err.__cause__, CheckpointError):
            raise err.__cause__ from None
        raise


def load_weights(
    module: nn.Module, state: Mapping[str, Tensor], path: str | Path, key: str | None, what: str | None = None
) -> None:
    """`module.load_state_dict(state)`, with one line naming the file when the weights do not fit."""
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [k for k in own if k in state and own[k].shape != state[k].shape]
    if missing or unexpected or shapes:
        what = what or f"the configured model ({type(module).__name__})"
        parts = [f"{len(v)} {label}" for label, v in (("missing", missing), ("unexpected", unexpected)) if v]
        if shapes:
            k = shapes[0]
            parts.append(
                f"{len(shapes)} of another shape, e.g. {k} {list(state[k].shape)} in the file, "
                f"{list(own[k].shape)} in the model"
            )
        first = (missing or unexpected or [None])[0]
        example = f" (e.g. {first})" if first and not shapes else ""
        raise CheckpointError(
            path,
            key,
            f"does not match {what}: {', '.join(parts)} weights{example}",
            "a checkpoint of the same model and options",
        )
    module.load_state_dict(state)


@contextlib.contextmanager
def exit_on_checkpoint_error() -> Iterator[None]:
    """For entry points: a CheckpointError ends the program with its one line (exit status 1)."""
    try:
        yield
    except CheckpointError as err:
        raise SystemExit(f"error: {err}") from None
