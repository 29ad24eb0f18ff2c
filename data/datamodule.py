"""LightningDataModule over any source (nuScenes, ETH/UCY, generator), with a parse cache.

A source knows its files and config and turns a split into records (+ maps); this module caches the
padded arrays of each split under `cache_dir`, keyed by the source's files (path, size, mtime), its
config and the loader code, so a second run skips parsing, and any change rebuilds.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import pickle
from pathlib import Path
from typing import Any, Protocol

import lightning as L
import numpy as np
from hydra.utils import instantiate
from omegaconf import DictConfig
from torch.utils.data import DataLoader, SequentialSampler

from advdo.atomic import atomic_path
from data.scenes import BucketBatchSampler, MapStore, Record, SceneArrays, SceneDataset
from data.tables import DataError

log = logging.getLogger(__name__)
CACHE_VERSION = 1
SPLITS = ("train", "val", "test")


class Source(Protocol):
    name: str
    dt: float

    def files(self, split: str) -> list[Path]: ...

    def config(self) -> dict: ...

    def load(self, split: str) -> tuple[list[Record], MapStore | None]: ...


def _cache_key(source: Source, split: str, extra: dict) -> str:
    files = [(str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in source.files(split)]
    code = hashlib.sha1()
    for module in (inspect.getmodule(type(source)), inspect.getmodule(SceneArrays)):
        code.update(Path(inspect.getfile(module)).read_bytes())
    payload = {
        "version": CACHE_VERSION,
        "source": source.name,
        "split": split,
        "config": source.config(),
        "extra": extra,
        "files": files,
        "code": code.hexdigest(),
    }
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def load_split(source: Source, split: str, cache_dir: str | Path | None) -> SceneDataset:
    """The split as a SceneDataset, from the cache when its key matches."""
    extra = getattr(source, "dense_info", lambda: {})()
    path = None
    if cache_dir is not None:
        cache = Path(cache_dir).expanduser()
        key = _cache_key(source, split, extra)
        path = cache / f"{source.name}-{split}-{key}.pkl"
        if path.is_file():
            with path.open("rb") as fh:
                arrays, maps = pickle.load(fh)
            log.info("loaded %s/%s from cache %s", source.name, split, path)
            return SceneDataset(arrays, dt=source.dt, maps=maps, name=f"{source.name}/{split}", **extra)
    records, maps = source.load(split)
    arrays = SceneArrays.from_records(records, maps)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        for stale in path.parent.glob(f"{source.name}-{split}-*.pkl"):
            stale.unlink(missing_ok=True)
        with atomic_path(path) as tmp, tmp.open("wb") as fh:  # DDP ranks may write at once
            pickle.dump((arrays, maps), fh, protocol=pickle.HIGHEST_PROTOCOL)
    return SceneDataset(arrays, dt=source.dt, maps=maps, name=f"{source.name}/{split}", **extra)


def subset(dataset: SceneDataset, max_records: int | None, seed: int = 0) -> SceneDataset:
    """A seeded random subset of records (all of them when max_records is None or larger)."""
    if max_records is None or max_records >= len(dataset):
        return dataset
    return take(
        dataset, np.sort(np.random.default_rng(seed).choice(len(dataset), max_records, replace=False))
    )


def strided(dataset: SceneDataset, stride: int) -> SceneDataset:
    """Every `stride`-th record of each scene (its 1st, (stride + 1)-th, ... record in file order): a
    scene's records are consecutive frames, so this thins every scene and drops none (nuScenes val,
    stride 4: 1,030 of 3,790 records, 2,319 of 8,560 scored agents, all 185 scenes; a global stride
    would drop 4 short scenes)."""
    if stride == 1:
        return dataset
    _, scene = np.unique(np.asarray(dataset.arrays.scene_name), return_inverse=True)
    order = np.argsort(scene, kind="stable")
    first = np.r_[0, np.flatnonzero(np.diff(scene[order])) + 1]  # start of each scene in `order`
    rank = np.empty(len(scene), dtype=np.int64)
    rank[order] = np.arange(len(scene)) - np.repeat(first, np.diff(np.r_[first, len(scene)]))
    return take(dataset, np.flatnonzero(rank % stride == 0))


def take(dataset: SceneDataset, keep: np.ndarray) -> SceneDataset:
    """The records at indices `keep`, in that order."""
    a = dataset.arrays
    fields = {
        name: (value[keep] if isinstance(value, np.ndarray) else value)
        for name, value in vars(a).items()
        if name != "scene_name"
    }
    arrays = SceneArrays(scene_name=[a.scene_name[i] for i in keep], **fields)
    return SceneDataset(
        arrays, dataset.dt, dataset.maps, dataset.dense_dt, dataset.dense_hist_steps, dataset.name
    )


class TrajectoryDataModule(L.LightningDataModule):
    """Train/val/test loaders of padded multi-scene SceneBatches; a stage loads only the splits it uses."""

    def __init__(
        self,
        source: Source,
        batch_size: int = 32,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        bucket_by_agents: bool = False,
        cache_dir: str | Path | None = None,
        max_train_records: int | None = None,
        seed: int = 0,
        test_stride: int = 1,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise DataError(f"data.batch_size must be >= 1, got {batch_size}")
        self.source = source
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.num_workers = num_workers
        self.bucket_by_agents = bucket_by_agents
        self.cache_dir = cache_dir
        self.max_train_records = max_train_records
        self.seed = seed
        if not isinstance(test_stride, int) or test_stride < 1:
            raise DataError(f"data.test_stride must be an integer >= 1, got {test_stride!r}")
        self.test_stride = test_stride
        self.datasets: dict[str, SceneDataset] = {}
        self.parsed: dict[str, SceneDataset] = {}

    def dataset(self, split: str) -> SceneDataset:
        """The split's records: train subset by `max_train_records`, test thinned by `test_stride`."""
        if split not in self.datasets:
            ds = self._parsed(split)
            if split == "train":
                ds = subset(ds, self.max_train_records, self.seed)
            elif split == "test":
                ds = strided(ds, self.test_stride)
            log.info("%s: %d records, %d scored agents", ds.name, len(ds), ds.num_scored_agents)
            self.datasets[split] = ds
        return self.datasets[split]

    def _parsed(self, split: str) -> SceneDataset:
        """The whole split, parsed once even when two splits name the same files (data.test_split=val)."""
        if split not in self.parsed:
            same = [
                s for s in self.parsed if s != "train" and self.source.files(s) == self.source.files(split)
            ]
            if split != "train" and same and self.source.files(split):
                self.parsed[split] = self.parsed[same[0]]
            else:
                self.parsed[split] = load_split(self.source, split, self.cache_dir)
        return self.parsed[split]

    def setup(self, stage: str | None = None) -> None:
        needed = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for split in needed.get(stage, SPLITS) if stage else SPLITS:
            self.dataset(split)

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        ds = self.dataset(split)
        size = self.batch_size if split == "train" else self.eval_batch_size
        common: dict[str, Any] = {
            "collate_fn": ds.collate,
            "num_workers": self.num_workers,
            "persistent_workers": self.num_workers > 0,
        }
        if self.bucket_by_agents and split == "train":
            # training only: bucketed eval batches would put the smallest scenes first, so the first
            # batches (`max_batches`, validation attacks, figures) would not be a sample of the split
            sampler = BucketBatchSampler(
                SequentialSampler(ds), ds.arrays.num_agents, size, shuffle=shuffle, seed=self.seed
            )
            return DataLoader(ds, batch_sampler=sampler, **common)
        return DataLoader(ds, batch_size=size, shuffle=shuffle, **common)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)


def datamodule_from_config(
    cfg: DictConfig, cache_dir: str | Path | None, seed: int = 0
) -> TrajectoryDataModule:
    """Build the DataModule from a `data` config node (conf/data/*.yaml)."""
    return TrajectoryDataModule(
        source=instantiate(cfg.source),
        batch_size=cfg.batch_size,
        eval_batch_size=cfg.get("eval_batch_size"),
        num_workers=cfg.get("num_workers", 0),
        bucket_by_agents=cfg.get("bucket_by_agents", False),
        cache_dir=cache_dir,
        max_train_records=cfg.get("max_train_records"),
        seed=seed,
        test_stride=cfg.get("test_stride", 1),
    )
