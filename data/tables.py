"""Strict reading of the whitespace-separated label files, and dense per-scene track grids.

Every problem is a `DataError` that names the file, the line and what to do about it: nothing bad is
skipped silently into an empty or shifted dataset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """Bad or missing input data; the message names the file (and line) or the config key."""


def read_table(path: Path, num_columns: int, text_columns: tuple[int, ...] = ()) -> tuple[np.ndarray, list]:
    """Parse a whitespace-separated file into a float64 [rows, num_columns] array.

    Columns in `text_columns` are returned separately as lists of strings (and hold NaN in the array).
    """
    rows: list[list[float]] = []
    texts: list[list[str]] = [[] for _ in text_columns]
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise DataError(f"cannot read {path}: {err}") from err
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != num_columns:
            raise DataError(
                f"{path}:{number}: expected {num_columns} columns, found {len(fields)} "
                f"(line: {line.strip()[:80]!r})"
            )
        values = []
        for col, value in enumerate(fields):
            if col in text_columns:
                texts[text_columns.index(col)].append(value)
                values.append(math.nan)
                continue
            try:
                parsed = float(value)
            except ValueError:
                raise DataError(f"{path}:{number}: column {col} is not a number: {value!r}") from None
            if not math.isfinite(parsed):
                raise DataError(f"{path}:{number}: column {col} is {value!r}; every value must be finite")
            values.append(parsed)
        rows.append(values)
    if not rows:
        raise DataError(f"{path} holds no rows; remove the file or regenerate it")
    return np.asarray(rows, dtype=np.float64), texts


@dataclass
class TrackGrid:
    """Tracks of one scene on a dense (frame, agent) grid; `line[f, a]` is the source line (1-based)."""

    present: np.ndarray  # [F, A] bool
    values: np.ndarray  # [F, A, C] float64 (the table's columns), NaN where absent
    frames: np.ndarray  # [F] frame index of each grid row
    ids: np.ndarray  # [A] track id of each grid column
    line: np.ndarray  # [F, A] int


def track_grid(path: Path, table: np.ndarray, frame_col: int, id_col: int, frame_step: int = 1) -> TrackGrid:
    """Arrange rows on a (frame, id) grid; duplicated (frame, id) pairs are an error naming both lines."""
    raw_frames = table[:, frame_col]
    if np.any(np.abs(raw_frames - np.round(raw_frames)) > 1e-6) or np.any(
        np.round(raw_frames) % frame_step != 0
    ):
        bad = int(np.flatnonzero((np.round(raw_frames) % frame_step != 0) | (raw_frames % 1 != 0))[0])
        raise DataError(
            f"{path}:{bad + 1}: frame index {raw_frames[bad]} is not a multiple of the frame step "
            f"{frame_step}"
        )
    frame_idx = (np.round(raw_frames).astype(np.int64)) // frame_step
    ids, agent_idx = np.unique(table[:, id_col], return_inverse=True)
    first = frame_idx.min()
    num_frames = int(frame_idx.max() - first + 1)
    flat = (frame_idx - first) * len(ids) + agent_idx
    order = np.argsort(flat, kind="stable")
    dup = np.flatnonzero(np.diff(flat[order]) == 0)
    if dup.size:
        a, b = sorted((int(order[dup[0]]) + 1, int(order[dup[0] + 1]) + 1))
        raise DataError(
            f"{path}:{b}: duplicated (frame, id) = ({raw_frames[b - 1]:g}, {table[b - 1, id_col]:g}), "
            f"first seen on line {a}; each agent may appear once per frame"
        )
    present = np.zeros((num_frames, len(ids)), bool)
    values = np.full((num_frames, len(ids), table.shape[1]), np.nan)
    line = np.zeros((num_frames, len(ids)), np.int64)
    present.flat[flat] = True
    values.reshape(-1, table.shape[1])[flat] = table
    line.flat[flat] = np.arange(1, len(table) + 1)
    frames = (np.arange(num_frames) + first) * frame_step
    return TrackGrid(present=present, values=values, frames=frames, ids=ids, line=line)


def windows(x: np.ndarray, start: int, length: int, fill) -> np.ndarray:
    """Sliding windows over axis 0: out[f, j] = x[f + start + j] (fill outside): [F, length, ...]."""
    num = x.shape[0]
    idx = np.arange(num)[:, None] + start + np.arange(length)[None, :]
    valid = (idx >= 0) & (idx < num)
    out = x[np.clip(idx, 0, num - 1)]
    mask_shape = valid.shape + (1,) * (x.ndim - 1)
    return np.where(valid.reshape(mask_shape), out, fill)


def backfill(values: np.ndarray, mask: np.ndarray, prefer_earlier: bool = False) -> np.ndarray:
    """Replace unobserved steps (mask False) along axis -2 with the nearest later, else earlier, observed
    value (`prefer_earlier`: the nearest earlier, else later one).

    values [..., S, C], mask [..., S]; rows with no observed step are left as they are.
    """
    s = mask.shape[-1]
    steps = np.arange(s)
    later = np.where(mask, steps, s)
    nxt = np.minimum.accumulate(later[..., ::-1], axis=-1)[..., ::-1]
    earlier = np.where(mask, steps, -1)
    prv = np.maximum.accumulate(earlier, axis=-1)
    if prefer_earlier:
        src = np.where(prv >= 0, prv, np.minimum(nxt, s - 1))
    else:
        src = np.where(nxt < s, nxt, np.maximum(prv, 0))
    return np.take_along_axis(values, src[..., None], axis=-2)
