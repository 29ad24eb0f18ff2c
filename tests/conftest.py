"""Shared fixtures. Real-data tests use `data_root`: skipped without ADVDO_DATA_ROOT, failed when
ADVDO_REQUIRE_DATA=1 and the data is missing."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def _real_data_root() -> Path | None:
    root = os.environ.get("ADVDO_DATA_ROOT")
    if root and (Path(root) / "nuscenes_pred").is_dir() and (Path(root) / "eth_ucy").is_dir():
        return Path(root)
    return None


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = _real_data_root()
    if root is None:
        message = (
            f"real data not found: ADVDO_DATA_ROOT={os.environ.get('ADVDO_DATA_ROOT')!r} must hold "
            f"nuscenes_pred/ and eth_ucy/"
        )
        if os.environ.get("ADVDO_REQUIRE_DATA") == "1":
            pytest.fail(message + " (ADVDO_REQUIRE_DATA=1)")
        pytest.skip(message)
    return root


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


# Under pytest-xdist each worker gets its share of the cores: n workers with the default thread count each
# would oversubscribe the machine and run slower than one process.
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def nuscenes_val(data_root, cache_dir):
    """The real nuScenes val split (parsed once per test session)."""
    from data.datamodule import load_split
    from data.nuscenes import NuScenesSource

    return load_split(NuScenesSource(data_root), "val", cache_dir)
