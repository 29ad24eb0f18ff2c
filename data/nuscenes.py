"""nuScenes prediction labels (AgentFormer's label format) and raster maps (`data=nuscenes`).

Layout under the data root (see the shared data README): `nuscenes_pred/label/<split>/scene-XXXX.txt`
(18 columns per row: frame, track id, class, 7 unused, width, height, length, x, z, y, yaw, challenge
flag) and `nuscenes_pred/map_0.1/scene-XXXX.png` + `meta_scene-XXXX.txt` (x_min, y_min, px/m).

A record is one scene at one current frame f. Its agents are those present at f with at least
`min_history` observed steps among the H history frames (f - H + 1 .. f) and all T future frames;
`pred_mask` is the challenge flag of the agent's row at frame f. Missing history steps are masked and
back-filled with the nearest observed value.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from data.batch import PEDESTRIAN, VEHICLE
from data.scenes import MapStore, Record
from data.tables import DataError, backfill, read_table, track_grid, windows

NUM_COLUMNS = 18
FRAME, TRACK, CLASS, X, Y, YAW, FLAG = 0, 1, 2, 13, 15, 16, 17
AGENT_TYPES = {
    "Car": VEHICLE,
    "Truck": VEHICLE,
    "Bus": VEHICLE,
    "Emergency": VEHICLE,
    "Construction": VEHICLE,
    "Pedestrian": PEDESTRIAN,
}


def scene_records(
    path: Path, hist_len: int, fut_len: int, min_history: int, scored_only: bool, map_index: int = -1
) -> list[Record]:
    """All records of one label file."""
    table, (classes,) = read_table(path, NUM_COLUMNS, text_columns=(CLASS,))
    for number, name in enumerate(classes, start=1):
        if name not in AGENT_TYPES:
            raise DataError(
                f"{path}:{number}: unknown agent class {name!r}; expected one of {list(AGENT_TYPES)}"
            )
    flags = table[:, FLAG]
    if not np.isin(flags, (0.0, 1.0)).all():
        bad = int(np.flatnonzero(~np.isin(flags, (0.0, 1.0)))[0])
        raise DataError(f"{path}:{bad + 1}: challenge flag (column 17) must be 0 or 1, found {flags[bad]:g}")
    type_codes = np.array([AGENT_TYPES[c] for c in classes], np.float64)
    table[:, CLASS] = type_codes
    grid = track_grid(path, table, FRAME, TRACK)

    present = grid.present  # [F, A]
    hist_present = windows(present, -(hist_len - 1), hist_len, False).transpose(0, 2, 1)  # [F, A, H]
    fut_present = windows(present, 1, fut_len, False).transpose(0, 2, 1)  # [F, A, T]
    valid = present & (hist_present.sum(-1) >= min_history) & fut_present.all(-1)
    scored = valid & (np.nan_to_num(grid.values[..., FLAG]) > 0.5)

    pos = grid.values[..., [X, Y]]  # [F, A, 2]
    hist_pos = windows(pos, -(hist_len - 1), hist_len, np.nan).transpose(0, 2, 1, 3)  # [F, A, H, 2]
    hist_yaw = windows(grid.values[..., YAW], -(hist_len - 1), hist_len, np.nan).transpose(0, 2, 1)
    fut_pos = windows(pos, 1, fut_len, np.nan).transpose(0, 2, 1, 3)  # [F, A, T, 2]

    records = []
    keep = scored.any(axis=1) if scored_only else valid.any(axis=1)
    for f in np.flatnonzero(keep):
        agents = np.flatnonzero(valid[f])
        mask = hist_present[f, agents]
        hist = backfill(hist_pos[f, agents], mask)
        heading = backfill(hist_yaw[f, agents][..., None], mask)[..., 0]
        records.append(
            Record(
                hist=hist,
                hist_mask=mask,
                fut=fut_pos[f, agents],
                fut_mask=np.ones((len(agents), fut_len), bool),
                pred_mask=scored[f, agents],
                heading=heading,
                agent_type=grid.values[f, agents, CLASS].astype(np.int64),
                agent_id=grid.ids[agents].astype(np.int64),
                scene_name=path.stem,
                frame=int(grid.frames[f]),
                map_index=map_index,
            )
        )
    return records


def _require_map_file(path: Path, label: Path) -> None:
    if not path.is_file():
        raise DataError(
            f"missing map file {path} for label file {label.name}; restore it, or run without maps "
            f"(data.use_maps=false)"
        )


def read_map(map_dir: Path, scene: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Raster [3, rows, cols] uint8 (drivable, road dividers, lane dividers), world corner, px/m.

    The PNG was written by OpenCV (BGR on disk, transposed): read as RGB, channel 2 is drivable area;
    pixel row = (x - x_min) * scale, column = (y - y_min) * scale.
    """
    png, meta = map_dir / f"{scene}.png", map_dir / f"meta_{scene}.txt"
    for p in (png, meta):
        _require_map_file(p, Path(f"{scene}.txt"))
    values, _ = read_table(meta, 1)
    if values.shape[0] != 3:
        raise DataError(f"{meta}: expected 3 lines (x_min, y_min, pixels per metre), found {values.shape[0]}")
    x_min, y_min, scale = values[:, 0]
    try:
        rgb = np.asarray(Image.open(png).convert("RGB"))
    except OSError as err:
        raise DataError(f"cannot read map image {png}: {err}") from err
    image = np.ascontiguousarray(rgb[:, :, ::-1].transpose(2, 0, 1))  # BGR order = ours
    return image, np.array([x_min, y_min]), float(scale)


TUNE_EVERY = 10  # `<folder>:tune` holds every 10th scene (10 %), `<folder>:fit` the other 90 %


class NuScenesSource:
    """Loader of the nuScenes prediction labels and maps under `<root>/nuscenes_pred`."""

    name = "nuscenes"

    def __init__(
        self,
        root: str | Path,
        hist_len: int = 4,
        fut_len: int = 12,
        dt: float = 0.5,
        min_history: int = 2,
        use_maps: bool = True,
        splits: dict[str, str] | None = None,
        scored_only: bool = True,
    ) -> None:
        self.root = Path(root).expanduser()
        self.hist_len, self.fut_len, self.dt = hist_len, fut_len, dt
        self.min_history = min_history
        self.use_maps = use_maps
        self.splits = splits or {"train": "train", "val": "val", "test": "test"}
        self.scored_only = scored_only
        if min_history < 1 or min_history > hist_len:
            raise DataError(f"data.min_history must be in 1..{hist_len} (data.hist_len), got {min_history}")

    @property
    def base(self) -> Path:
        base = self.root / "nuscenes_pred"
        if not base.is_dir():
            raise DataError(
                f"data.root={self.root} has no nuscenes_pred/ folder; set data.root (or ADVDO_DATA_ROOT) to "
                f"the folder that holds nuscenes_pred/ and eth_ucy/"
            )
        return base

    def files(self, split: str) -> list[Path]:
        """Every file the split reads (labels, then maps), for the cache key."""
        paths = self.label_files(split)
        if self.use_maps:
            maps = self.base / "map_0.1"
            for label in list(paths):
                for p in (maps / f"{label.stem}.png", maps / f"meta_{label.stem}.txt"):
                    _require_map_file(p, label)
                    paths.append(p)
        return paths

    def label_files(self, split: str) -> list[Path]:
        """The split's scene files; `<folder>:tune` is every TUNE_EVERY-th scene of a folder (in name
        order), `<folder>:fit` the others, so that hyperparameters can be chosen on part of train."""
        spec = self.splits[split]
        folder_name, _, part = spec.partition(":")
        if part not in ("", "fit", "tune"):
            raise DataError(
                f"data.{split}_split={spec!r}: after ':' comes 'fit' or 'tune' (a part of the folder), "
                f"got {part!r}"
            )
        folder = self.base / "label" / folder_name
        if not folder.is_dir():
            existing = sorted(p.name for p in (self.base / "label").glob("*") if p.is_dir())
            raise DataError(
                f"split folder {folder} does not exist (data.{split}_split={spec!r}); "
                f"available: {existing}. The shared copy has no test folder: use data.test_split=val"
            )
        paths = sorted(folder.glob("scene-*.txt"))
        if not paths:
            raise DataError(f"split folder {folder} (data.{split}_split) holds no scene-*.txt label files")
        if part:
            tune = [i % TUNE_EVERY == TUNE_EVERY - 1 for i in range(len(paths))]
            paths = [p for p, t in zip(paths, tune, strict=True) if t == (part == "tune")]
        return paths

    def config(self) -> dict:
        return {
            "hist_len": self.hist_len,
            "fut_len": self.fut_len,
            "min_history": self.min_history,
            "use_maps": self.use_maps,
            "scored_only": self.scored_only,
        }

    def load(self, split: str) -> tuple[list[Record], MapStore | None]:
        labels = self.label_files(split)
        images, corners, scale = [], [], None
        records: list[Record] = []
        for i, path in enumerate(labels):
            if self.use_maps:
                image, corner, px_per_m = read_map(self.base / "map_0.1", path.stem)
                if scale is not None and px_per_m != scale:
                    raise DataError(f"map of {path.stem} has {px_per_m} px/m, others {scale}")
                scale = px_per_m
                images.append(image)
                corners.append(corner)
            scored_only = self.scored_only and split != "train"
            records += scene_records(
                path, self.hist_len, self.fut_len, self.min_history, scored_only, i if self.use_maps else -1
            )
        if not records:
            raise DataError(
                f"split {self.splits[split]!r} (data.{split}_split) yields no records with H={self.hist_len} "
                f"history (>= {self.min_history} observed) and T={self.fut_len} future frames"
            )
        maps = MapStore(images, np.stack(corners), scale) if self.use_maps else None
        return records, maps
