"""ETH/UCY pedestrian datasets with the leave-one-out protocol (`data=eth_ucy data.fold=...`).

Files `frame_id ped_id x y` (metres; frame ids step by 10 = 0.4 s). For fold F: test on `all_data/` of the
held-out sequences, train on `train/*_train.txt` of all others, validate on `val/*_val.txt` of all others.

A record is one sequence at one current frame; its agents are present at that frame with at least
`min_history` observed history frames (8 by default: the usual full-history protocol) and all 12 future
frames; every included agent with a full history is scored.

Heading: ETH/UCY gives none, so it is derived from the motion direction: atan2 of the displacement
from the previous frame. While a pedestrian moves less than `still_speed` m/s the last moving heading
is held; before its first movement a pedestrian faces 0 rad (+x). Only past and current frames are
used, so the heading at the current frame never depends on the future.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data.batch import PEDESTRIAN
from data.scenes import Record
from data.tables import DataError, backfill, read_table, track_grid, windows

FOLDS = {
    "eth": ["biwi_eth"],
    "hotel": ["biwi_hotel"],
    "univ": ["students001", "students003"],
    "zara1": ["crowds_zara01"],
    "zara2": ["crowds_zara02"],
}
SEQUENCES = [
    "biwi_eth",
    "biwi_hotel",
    "crowds_zara01",
    "crowds_zara02",
    "crowds_zara03",
    "students001",
    "students003",
    "uni_examples",
]


def motion_heading(pos: np.ndarray, present: np.ndarray, dt: float, still_speed: float) -> np.ndarray:
    """Heading [F, A] from past motion: direction of the displacement from the previous frame."""
    step = np.diff(pos, axis=0, prepend=pos[:1])  # [F, A, 2], displacement from the previous frame
    moved = np.concatenate([np.zeros_like(present[:1]), present[1:] & present[:-1]], axis=0)
    moving = moved & (np.linalg.norm(np.nan_to_num(step), axis=-1) > still_speed * dt)
    angle = np.arctan2(np.nan_to_num(step[..., 1]), np.nan_to_num(step[..., 0]))
    # hold the last moving heading (axis 0 is time); 0 before the first movement
    held = backfill(angle.T[..., None], moving.T, prefer_earlier=True)[..., 0].T
    return np.where(np.maximum.accumulate(moving, axis=0), held, 0.0)


def sequence_records(
    path: Path, hist_len: int, fut_len: int, min_history: int, dt: float, frame_step: int, still_speed: float
) -> list[Record]:
    table, _ = read_table(path, 4)
    grid = track_grid(path, table, 0, 1, frame_step=frame_step)
    present = grid.present
    pos = grid.values[..., 2:4]
    heading = motion_heading(pos, present, dt, still_speed)
    hist_present = windows(present, -(hist_len - 1), hist_len, False).transpose(0, 2, 1)
    fut_present = windows(present, 1, fut_len, False).transpose(0, 2, 1)
    valid = present & (hist_present.sum(-1) >= min_history) & fut_present.all(-1)
    full_history = hist_present.all(-1)
    hist_pos = windows(pos, -(hist_len - 1), hist_len, np.nan).transpose(0, 2, 1, 3)
    hist_heading = windows(heading, -(hist_len - 1), hist_len, 0.0).transpose(0, 2, 1)
    fut_pos = windows(pos, 1, fut_len, np.nan).transpose(0, 2, 1, 3)
    records = []
    for f in np.flatnonzero((valid & full_history).any(axis=1)):
        agents = np.flatnonzero(valid[f])
        mask = hist_present[f, agents]
        records.append(
            Record(
                hist=backfill(hist_pos[f, agents], mask),
                hist_mask=mask,
                fut=fut_pos[f, agents],
                fut_mask=np.ones((len(agents), fut_len), bool),
                pred_mask=full_history[f, agents],
                heading=backfill(hist_heading[f, agents][..., None], mask)[..., 0],
                agent_type=np.full(len(agents), PEDESTRIAN, np.int64),
                agent_id=grid.ids[agents].astype(np.int64),
                scene_name=path.stem,
                frame=int(grid.frames[f]),
            )
        )
    return records


class EthUcySource:
    """Leave-one-out ETH/UCY under `<root>/eth_ucy`."""

    name = "eth_ucy"

    def __init__(
        self,
        root: str | Path,
        fold: str = "eth",
        hist_len: int = 8,
        fut_len: int = 12,
        dt: float = 0.4,
        min_history: int = 8,
        frame_step: int = 10,
        still_speed: float = 0.2,
    ) -> None:
        if fold not in FOLDS:
            raise DataError(f"data.fold={fold!r} is not a fold; choose one of {list(FOLDS)}")
        if min_history < 1 or min_history > hist_len:
            raise DataError(f"data.min_history must be in 1..{hist_len} (data.hist_len), got {min_history}")
        self.root = Path(root).expanduser()
        self.fold = fold
        self.hist_len, self.fut_len, self.dt = hist_len, fut_len, dt
        self.min_history, self.frame_step, self.still_speed = min_history, frame_step, still_speed

    @property
    def base(self) -> Path:
        base = self.root / "eth_ucy"
        if not base.is_dir():
            raise DataError(
                f"data.root={self.root} has no eth_ucy/ folder; set data.root (or ADVDO_DATA_ROOT) to the "
                f"folder that holds nuscenes_pred/ and eth_ucy/"
            )
        return base

    def files(self, split: str) -> list[Path]:
        held_out = FOLDS[self.fold]
        others = [s for s in SEQUENCES if s not in held_out]
        if split == "test":
            paths = [self.base / "all_data" / f"{s}.txt" for s in held_out]
        elif split == "train":
            paths = [self.base / "train" / f"{s}_train.txt" for s in others]
        else:
            paths = [self.base / "val" / f"{s}_val.txt" for s in others]
        for p in paths:
            if not p.is_file():
                raise DataError(f"missing ETH/UCY file {p} needed by the {split} split of fold {self.fold!r}")
        return paths

    def config(self) -> dict:
        return {
            "fold": self.fold,
            "hist_len": self.hist_len,
            "fut_len": self.fut_len,
            "min_history": self.min_history,
            "frame_step": self.frame_step,
            "still_speed": self.still_speed,
        }

    def load(self, split: str) -> tuple[list[Record], None]:
        records: list[Record] = []
        for path in self.files(split):
            records += sequence_records(
                path,
                self.hist_len,
                self.fut_len,
                self.min_history,
                self.dt,
                self.frame_step,
                self.still_speed,
            )
        if not records:
            raise DataError(f"the {split} split of ETH/UCY fold {self.fold!r} yields no records")
        return records, None
